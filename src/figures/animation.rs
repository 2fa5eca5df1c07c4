//! Animations of a run (`run --animate`): `trajectories.gif` and `trajectories.html`, a page
//! with no outside resources (its data inline, drawn on a canvas) with play/pause and a time
//! slider. Both show the world (obstacles, Ω filled, Ω^ε dashed), each agent's path so far, the
//! agents, and the communication edges (pairs closer than d_c) shaded by their weight a_ij, with
//! the time.
//!
//! Frames: every recorded instant up to [`MAX_FRAMES`], else that many evenly spaced (the first
//! and last included), played in [`CLIP_SECONDS`] — a paper run (16 001 instants) is a 10 s clip
//! at 20 frames per second.

use super::{AGENT_COLORS, equal_ranges, err, register_font, tick, world_chart};
use crate::error::{Error, Result};
use crate::metrics::TrajectorySample;
use crate::model::Model;
use crate::model::terms::weight_matrix;
use glam::DVec2;
use plotters::coord::Shift;
use plotters::prelude::*;

/// Frames of an animation at most.
pub const MAX_FRAMES: usize = 200;
/// Length of a clip of [`MAX_FRAMES`] frames; fewer frames keep the same frame rate.
pub const CLIP_SECONDS: f64 = 10.0;
/// GIF frame size in pixels.
const GIF_SIZE: (u32, u32) = (640, 540);

/// One frame: the time and every agent's position.
struct Frame {
    t: f64,
    x: Vec<DVec2>,
}

/// The frames of a run's recorded trajectory (samples ordered by time, then agent).
fn frames(samples: &[TrajectorySample], n: usize) -> Vec<Frame> {
    let all: Vec<Frame> = samples
        .chunks(n.max(1))
        .filter(|c| c.len() == n)
        .map(|c| Frame {
            t: c[0].t,
            x: c.iter().map(|s| s.x).collect(),
        })
        .collect();
    if all.len() <= MAX_FRAMES {
        return all;
    }
    let last = all.len() - 1;
    let mut picked: Vec<usize> = (0..MAX_FRAMES)
        .map(|k| (k * last + (MAX_FRAMES - 1) / 2) / (MAX_FRAMES - 1))
        .collect();
    picked.dedup();
    let mut all: Vec<Option<Frame>> = all.into_iter().map(Some).collect();
    picked.into_iter().filter_map(|k| all[k].take()).collect()
}

/// Milliseconds per frame: [`CLIP_SECONDS`] over [`MAX_FRAMES`] (50 ms, 20 per second).
fn frame_ms() -> u32 {
    (CLIP_SECONDS * 1000.0 / MAX_FRAMES as f64).round() as u32
}

/// The colour of an edge of weight `a` in [0, 1]: pale blue (a link only just in range) to
/// dark blue (full weight).
fn edge_color(a: f64) -> RGBColor {
    let t = a.clamp(0.0, 1.0);
    let mix = |p: f64, q: f64| (p + t * (q - p)).round() as u8;
    RGBColor(mix(170.0, 0.0), mix(200.0, 40.0), mix(240.0, 160.0))
}

/// Edges of a frame: (i, j, a_ij) for every pair closer than d_c.
fn edges(model: &Model, x: &[DVec2]) -> Vec<(usize, usize, f64)> {
    let n = x.len();
    let a = weight_matrix(model, x);
    let mut out = Vec::new();
    for i in 0..n {
        for j in i + 1..n {
            if x[i].distance(x[j]) < model.d_c {
                out.push((i, j, a[i * n + j]));
            }
        }
    }
    out
}

struct GifFrame<'a> {
    model: &'a Model,
    frames: &'a [Frame],
    k: usize,
}

impl GifFrame<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let all = self
            .frames
            .iter()
            .flat_map(|f| f.x.iter().map(|p| (p.x, p.y)));
        let mut chart = world_chart(root, "", self.model, all)?;
        let frame = &self.frames[self.k];
        let n = frame.x.len();
        for i in 0..n {
            let color = AGENT_COLORS[i % AGENT_COLORS.len()];
            chart
                .draw_series(LineSeries::new(
                    self.frames[..=self.k].iter().map(|f| (f.x[i].x, f.x[i].y)),
                    color.mix(0.5).stroke_width(1),
                ))
                .map_err(err)?;
        }
        for (i, j, a) in edges(self.model, &frame.x) {
            let (p, q) = (frame.x[i], frame.x[j]);
            chart
                .draw_series(LineSeries::new(
                    [(p.x, p.y), (q.x, q.y)],
                    edge_color(a).stroke_width(1 + (2.0 * a).round() as u32),
                ))
                .map_err(err)?;
        }
        for (i, p) in frame.x.iter().enumerate() {
            let color = AGENT_COLORS[i % AGENT_COLORS.len()];
            chart
                .draw_series(std::iter::once(Circle::new((p.x, p.y), 5, color.filled())))
                .map_err(err)?;
        }
        root.draw(&Text::new(
            format!("t = {}", tick(&frame.t)),
            (70, 12),
            ("sans-serif", 18).into_font(),
        ))
        .map_err(err)?;
        Ok(())
    }
}

/// The 256 most frequent colours of `frames` (RGB bytes), counted on every 7th pixel. The
/// frames are flat colours plus anti-aliasing, so these are exactly the colours drawn (agents,
/// edges, world) and only blends between them fall to a nearest entry.
fn palette(frames: &[Vec<u8>]) -> Vec<[u8; 3]> {
    let mut counts: std::collections::HashMap<[u8; 3], usize> = Default::default();
    for f in frames {
        for p in f.chunks_exact(3).step_by(7) {
            *counts.entry([p[0], p[1], p[2]]).or_default() += 1;
        }
    }
    let mut by_count: Vec<([u8; 3], usize)> = counts.into_iter().collect();
    // Ties by colour, so that the palette does not depend on the hash order.
    by_count.sort_by(|a, b| b.1.cmp(&a.1).then(a.0.cmp(&b.0)));
    by_count.into_iter().take(256).map(|(c, _)| c).collect()
}

/// Each pixel's index in `palette`: its own colour, else the nearest by squared distance.
fn indices(frame: &[u8], palette: &[[u8; 3]]) -> Vec<u8> {
    let mut cache: std::collections::HashMap<[u8; 3], u8> = palette
        .iter()
        .enumerate()
        .map(|(k, c)| (*c, k as u8))
        .collect();
    frame
        .chunks_exact(3)
        .map(|p| {
            let c = [p[0], p[1], p[2]];
            *cache.entry(c).or_insert_with(|| {
                let d = |q: &[u8; 3]| -> i32 {
                    (0..3).map(|k| (c[k] as i32 - q[k] as i32).pow(2)).sum()
                };
                (0..palette.len())
                    .min_by_key(|&k| d(&palette[k]))
                    .unwrap_or(0) as u8
            })
        })
        .collect()
}

/// The run as an animated GIF, looping, with one palette for every frame.
pub fn gif(model: &Model, samples: &[TrajectorySample]) -> Result<Vec<u8>> {
    use rayon::prelude::*;
    register_font();
    let fail = |why: String| Error::Write {
        path: "trajectories.gif".into(),
        why,
    };
    let frames = frames(samples, model.n);
    let (w, h) = GIF_SIZE;
    let images = (0..frames.len())
        .into_par_iter()
        .map(|k| {
            let mut buf = vec![0u8; (w * h * 3) as usize];
            {
                let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
                GifFrame {
                    model,
                    frames: &frames,
                    k,
                }
                .draw(&root)?;
                root.present().map_err(err)?;
            }
            Ok(buf)
        })
        .collect::<std::result::Result<Vec<_>, String>>()
        .map_err(fail)?;
    let colours = palette(&images);
    let indexed: Vec<Vec<u8>> = images.par_iter().map(|f| indices(f, &colours)).collect();
    let flat: Vec<u8> = colours.iter().flatten().copied().collect();
    let mut bytes = Vec::new();
    {
        let gif_err = |e: gif::EncodingError| fail(e.to_string());
        let mut enc = gif::Encoder::new(&mut bytes, w as u16, h as u16, &flat).map_err(gif_err)?;
        enc.set_repeat(gif::Repeat::Infinite).map_err(gif_err)?;
        for px in &indexed {
            let frame = gif::Frame {
                width: w as u16,
                height: h as u16,
                // GIF delays are in hundredths of a second.
                delay: (frame_ms() / 10) as u16,
                buffer: std::borrow::Cow::Borrowed(px),
                ..gif::Frame::default()
            };
            enc.write_frame(&frame).map_err(gif_err)?;
        }
    }
    Ok(bytes)
}

/// The page of `trajectories.html`; `__TITLE__` and `__DATA__` are filled in.
const PAGE: &str = include_str!("animation.html");

/// Canvas size of the page; the world is drawn at equal scale inside it.
const CANVAS: (f64, f64) = (800.0, 640.0);

/// The run as a self-contained HTML page.
pub fn html(model: &Model, samples: &[TrajectorySample], title: &str) -> Result<String> {
    let frames = frames(samples, model.n);
    let all = frames.iter().flat_map(|f| f.x.iter().map(|p| (p.x, p.y)));
    let world = all
        .chain(
            model
                .obstacles
                .iter()
                .flat_map(|o| super::circle(o.center, o.radius)),
        )
        .chain(super::destination(model));
    let (xr, yr) = equal_ranges(world, CANVAS.0, CANVAS.1).map_err(crate::error::Error::Figure)?;
    let pts = |v: Vec<(f64, f64)>| {
        v.into_iter()
            .filter(|(x, y)| x.is_finite() && y.is_finite())
            .map(|(x, y)| [x, y])
            .collect::<Vec<_>>()
    };
    let colors: Vec<String> = AGENT_COLORS
        .iter()
        .map(|c| format!("rgb({},{},{})", c.0, c.1, c.2))
        .collect();
    let data = serde_json::json!({
        "bounds": [xr.start, xr.end, yr.start, yr.end],
        "canvas": [CANVAS.0, CANVAS.1],
        "frame_ms": frame_ms(),
        "colors": colors,
        "omega": if model.goals.is_some() { Vec::new() } else { pts(super::ellipse(model, 1.0)) },
        "omega_eps": if model.goals.is_some() { Vec::new() } else { pts(super::ellipse(model, 1.0 - model.eps)) },
        "goals": model.goals.iter().flat_map(|g| g.at.iter().map(|p| [p.x, p.y, g.plan.radius])).collect::<Vec<_>>(),
        "obstacles": model.obstacles.iter().map(|o| [o.center.x, o.center.y, o.radius]).collect::<Vec<_>>(),
        "frames": frames.iter().map(|f| serde_json::json!({
            "t": f.t,
            "x": f.x.iter().map(|p| [p.x, p.y]).collect::<Vec<_>>(),
            "e": edges(model, &f.x).into_iter().map(|(i, j, a)| serde_json::json!([i, j, a])).collect::<Vec<_>>(),
        })).collect::<Vec<_>>(),
    });
    // Inline JSON in a script: `</` would end the script element early.
    let data = data.to_string().replace("</", "<\\/");
    let title = title
        .replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;");
    Ok(PAGE.replace("__TITLE__", &title).replace("__DATA__", &data))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn samples(instants: usize, n: usize) -> Vec<TrajectorySample> {
        (0..instants)
            .flat_map(|k| {
                (0..n).map(move |i| TrajectorySample {
                    t: k as f64 * 0.05,
                    agent: i,
                    x: DVec2::new(k as f64, i as f64),
                    u: None,
                    v: 0.0,
                    nominal: None,
                })
            })
            .collect()
    }

    #[test]
    fn frames_keep_the_first_and_last_instants_evenly_between() {
        let f = frames(&samples(16_001, 5), 5);
        assert_eq!(f.len(), MAX_FRAMES);
        assert_eq!(f[0].t, 0.0);
        assert!((f[MAX_FRAMES - 1].t - 800.0).abs() < 1e-9);
        let steps: Vec<f64> = f.windows(2).map(|w| w[1].x[0].x - w[0].x[0].x).collect();
        let (lo, hi) = steps
            .iter()
            .fold((f64::INFINITY, 0.0f64), |(a, b), s| (a.min(*s), b.max(*s)));
        assert!(hi - lo <= 1.0, "spacing {lo}..{hi}");
        assert_eq!(frames(&samples(30, 5), 5).len(), 30);
        assert_eq!(frame_ms(), 50);
    }

    #[test]
    fn the_page_embeds_its_data_and_nothing_from_outside() {
        let model = Model::new(&crate::Scenario::paper());
        let page = html(&model, &samples(3, 5), "a <b> & c").unwrap();
        assert!(page.contains("<title>distcbf: a &lt;b&gt; &amp; c</title>"));
        assert!(!page.contains("__DATA__") && !page.contains("__TITLE__"));
        assert!(!page.contains("http://") && !page.contains("https://") && !page.contains("src="));
        assert!(page.contains("\"frames\":[{"));
    }
}
