//! Figures, as PNG and SVG, through plotters: the paper's Fig. 1 (trajectories and communication
//! graphs at chosen instants) and Fig. 2 (λ2 over time) for a run, and for a batch histograms of
//! reach time and closest-pair distance and an overlay of every run's paths.
//!
//! Text is drawn with DejaVu Sans, bundled in `assets/fonts/` and registered at first use, so the
//! figures read the same on a machine without fonts. Every figure is rendered in memory and
//! written atomically.

pub mod animation;

use crate::error::{Error, Result};
use crate::metrics::{GraphSample, TrajectorySample};
use crate::model::Model;
use crate::output::write_atomic;
use glam::DVec2;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

fn register_font() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // The bundled font is a valid TrueType file; a failure would only leave text undrawn.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A rendered figure.
pub struct Figure {
    /// PNG bytes.
    pub png: Vec<u8>,
    /// SVG text.
    pub svg: String,
}

impl Figure {
    /// Writes `DIR/STEM.png` and `DIR/STEM.svg`.
    pub fn write(&self, dir: &Path, stem: &str) -> Result<()> {
        write_atomic(&dir.join(format!("{stem}.png")), &self.png)?;
        write_atomic(&dir.join(format!("{stem}.svg")), self.svg.as_bytes())
    }
}

/// Something drawn the same way on any backend.
trait Plot {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String>;
}

fn err(e: impl std::fmt::Display) -> String {
    e.to_string()
}

/// A figure's result with a drawing failure turned into a note on stderr (`what` names the
/// figure): the data a figure shows is never lost to it. Errors of writing pass through.
pub fn or_note(what: &str, r: Result<()>) -> Result<()> {
    match r {
        Err(Error::Figure(why)) => {
            eprintln!("note: {what} not drawn: {why}");
            Ok(())
        }
        r => r,
    }
}

/// `lo..hi` as an axis range: both ends finite and apart (equal ends are widened by 0.5 on each
/// side, or by half their size), else why there is nothing to draw.
fn axis(lo: f64, hi: f64, what: &str) -> std::result::Result<std::ops::Range<f64>, String> {
    let (lo, hi) = if hi == lo {
        let pad = (0.5 * lo.abs()).max(0.5);
        (lo - pad, hi + pad)
    } else {
        (lo, hi)
    };
    if lo.is_finite() && hi.is_finite() && (hi - lo).is_finite() && hi > lo {
        Ok(lo..hi)
    } else {
        Err(format!(
            "the {what} has no finite extent ({lo:e} to {hi:e})"
        ))
    }
}

fn render(p: &impl Plot, (w, h): (u32, u32)) -> Result<Figure> {
    register_font();
    let fail = Error::Figure;
    let mut buf = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area();
        p.draw(&root).map_err(fail)?;
        root.present().map_err(|e| fail(e.to_string()))?;
    }
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(&buf, w, h, image::ColorType::Rgb8)
        .map_err(|e| Error::Write {
            path: "figure.png".into(),
            why: e.to_string(),
        })?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (w, h)).into_drawing_area();
        p.draw(&root).map_err(fail)?;
        root.present().map_err(|e| fail(e.to_string()))?;
    }
    Ok(Figure { png, svg })
}

use image::ImageEncoder;

/// The boundary of {x : (x − x̄)ᵀΣ(x − x̄) ≤ level} as a closed polygon.
fn ellipse(model: &Model, level: f64) -> Vec<(f64, f64)> {
    // Σ = R diag(l1, l2) Rᵀ (closed form for a symmetric 2×2 matrix).
    let s = model.target_sigma;
    let (a, b, d) = (s.x_axis.x, s.y_axis.x, s.y_axis.y);
    let tr = a + d;
    let disc = ((a - d) * (a - d) / 4.0 + b * b).sqrt();
    // The smaller eigenvalue from the determinant: tr/2 − disc cancels to 0 when l1 ≫ l2.
    let l1 = tr / 2.0 + disc;
    let l2 = (a * d - b * b) / l1;
    let v1 = if b.abs() > 1e-15 {
        DVec2::new(l1 - d, b).normalize()
    } else if a >= d {
        DVec2::X
    } else {
        DVec2::Y
    };
    let v2 = v1.perp();
    (0..=96)
        .map(|k| {
            let t = k as f64 / 96.0 * std::f64::consts::TAU;
            let p = model.target_center
                + (level / l1).sqrt() * t.cos() * v1
                + (level / l2).sqrt() * t.sin() * v2;
            (p.x, p.y)
        })
        .collect()
}

/// The outline of where the agents are headed: Ω, or in a `goal` run every agent's goal disc.
fn destination(model: &Model) -> Vec<(f64, f64)> {
    match &model.goals {
        None => ellipse(model, 1.0),
        Some(g) => {
            g.at.iter()
                .flat_map(|p| circle(*p, g.plan.radius))
                .collect()
        }
    }
}

fn circle(c: DVec2, r: f64) -> Vec<(f64, f64)> {
    (0..=64)
        .map(|k| {
            let t = k as f64 / 64.0 * std::f64::consts::TAU;
            (c.x + r * t.cos(), c.y + r * t.sin())
        })
        .collect()
}

/// Agents past this many share one legend entry and get smaller markers.
const LEGEND_AGENTS: usize = 12;

const AGENT_COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// The legend of a chart's labelled series, in the one style of every figure.
fn legend<'a, DB: DrawingBackend + 'a, CT: plotters::coord::CoordTranslate>(
    chart: &mut ChartContext<'a, DB, CT>,
    position: SeriesLabelPosition,
) -> std::result::Result<(), String> {
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .label_font(("sans-serif", 12))
        .position(position)
        .draw()
        .map_err(err)
}

/// A tick label: the value rounded to 1e-9 and printed in its shortest form, so that ticks read
/// 464, 0.5 and 2 rather than 464.0, 0.5000000001 and 2.0.
fn tick(v: &f64) -> String {
    let r = (v * 1e9).round() / 1e9;
    if r == 0.0 { "0".into() } else { format!("{r}") }
}

/// x and y ranges around `points`, widened so that one unit is as long on both axes for a plot
/// area of `w`×`h` pixels.
fn equal_ranges(
    points: impl Iterator<Item = (f64, f64)>,
    w: f64,
    h: f64,
) -> std::result::Result<(std::ops::Range<f64>, std::ops::Range<f64>), String> {
    let (mut x0, mut x1, mut y0, mut y1) = (
        f64::INFINITY,
        f64::NEG_INFINITY,
        f64::INFINITY,
        f64::NEG_INFINITY,
    );
    // A point off to infinity (an ellipse of a degenerate Σ) has no place on a chart.
    for (x, y) in points.filter(|(x, y)| x.is_finite() && y.is_finite()) {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return Ok((-1.0..1.0, -1.0..1.0));
    }
    let pad = 0.05 * (x1 - x0).max(y1 - y0).max(1e-3);
    let (mut x0, mut x1, mut y0, mut y1) = (x0 - pad, x1 + pad, y0 - pad, y1 + pad);
    let scale = ((x1 - x0) / w).max((y1 - y0) / h);
    let (cx, cy) = (x0 / 2.0 + x1 / 2.0, y0 / 2.0 + y1 / 2.0);
    x0 = cx - scale * w / 2.0;
    x1 = cx + scale * w / 2.0;
    y0 = cy - scale * h / 2.0;
    y1 = cy + scale * h / 2.0;
    Ok((axis(x0, x1, "plane")?, axis(y0, y1, "plane")?))
}

type WorldChart<'a, DB> = ChartContext<
    'a,
    DB,
    Cartesian2d<plotters::coord::types::RangedCoordf64, plotters::coord::types::RangedCoordf64>,
>;

/// A chart of the plane at equal scale around `points`, the obstacles and Ω, with the world drawn.
fn world_chart<'a, DB: DrawingBackend>(
    root: &'a DrawingArea<DB, Shift>,
    title: &str,
    model: &Model,
    points: impl Iterator<Item = (f64, f64)>,
) -> std::result::Result<WorldChart<'a, DB>, String> {
    let pts = points
        .chain(
            model
                .obstacles
                .iter()
                .flat_map(|o| circle(o.center, o.radius)),
        )
        .chain(destination(model));
    let (w, h) = root.dim_in_pixel();
    let (xr, yr) = equal_ranges(pts, w as f64 - 80.0, h as f64 - 90.0)?;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(10)
        .x_label_area_size(35)
        .y_label_area_size(45)
        .build_cartesian_2d(xr, yr)
        .map_err(err)?;
    chart
        .configure_mesh()
        .x_desc("x₁")
        .y_desc("x₂")
        .x_label_formatter(&tick)
        .y_label_formatter(&tick)
        .label_style(("sans-serif", 13))
        .light_line_style(WHITE.mix(0.0))
        .draw()
        .map_err(err)?;
    draw_world(&mut chart, model)?;
    Ok(chart)
}

/// The world: obstacles, Ω (filled) and Ω^ε (dashed), or in a `goal` run each agent's goal
/// (a ring of its radius, in the agent's colour, and a cross at its centre).
fn draw_world<DB: DrawingBackend>(
    chart: &mut WorldChart<'_, DB>,
    model: &Model,
) -> std::result::Result<(), String> {
    if let Some(g) = &model.goals {
        for (i, p) in g.at.iter().enumerate() {
            let color = AGENT_COLORS[i % AGENT_COLORS.len()];
            let mut ring = circle(*p, g.plan.radius);
            ring.push(ring[0]);
            chart
                .draw_series(std::iter::once(PathElement::new(
                    ring,
                    color.stroke_width(1),
                )))
                .map_err(err)?;
            chart
                .draw_series(std::iter::once(Cross::new((p.x, p.y), 4, color)))
                .map_err(err)?;
        }
    } else {
        draw_target(chart, model)?;
    }
    for o in &model.obstacles {
        chart
            .draw_series(std::iter::once(Polygon::new(
                circle(o.center, o.radius),
                RGBColor(230, 120, 120).mix(0.45).filled(),
            )))
            .map_err(err)?;
    }
    Ok(())
}

/// Ω (filled) and Ω^ε (dashed).
fn draw_target<DB: DrawingBackend>(
    chart: &mut WorldChart<'_, DB>,
    model: &Model,
) -> std::result::Result<(), String> {
    chart
        .draw_series(std::iter::once(Polygon::new(
            ellipse(model, 1.0),
            RGBColor(120, 200, 120).mix(0.35).filled(),
        )))
        .map_err(err)?
        .label("target Ω")
        .legend(|(x, y)| {
            Rectangle::new(
                [(x, y - 5), (x + 12, y + 5)],
                RGBColor(120, 200, 120).mix(0.5).filled(),
            )
        });
    chart
        .draw_series(DashedLineSeries::new(
            ellipse(model, 1.0 - model.eps),
            6,
            4,
            RGBColor(40, 120, 40).stroke_width(1),
        ))
        .map_err(err)?
        .label("Ωε = {V ≤ 0}")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 12, y)], RGBColor(40, 120, 40)));
    Ok(())
}

struct Trajectories<'a> {
    model: &'a Model,
    samples: &'a [TrajectorySample],
    snapshots: Vec<f64>,
}

impl Plot for Trajectories<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let n = self.model.n;
        // Markers shrink for a swarm, so that neighbours stay apart.
        let (dot, cross): (i32, i32) = if n <= LEGEND_AGENTS { (4, 6) } else { (2, 3) };
        let pts = self.samples.iter().map(|s| (s.x.x, s.x.y));
        let mut chart = world_chart(
            root,
            "Trajectories and communication graphs",
            self.model,
            pts,
        )?;
        for i in 0..n {
            let color = AGENT_COLORS[i % AGENT_COLORS.len()];
            let path: Vec<(f64, f64)> = self
                .samples
                .iter()
                .filter(|s| s.agent == i)
                .map(|s| (s.x.x, s.x.y))
                .collect();
            let series = chart
                .draw_series(DashedLineSeries::new(
                    path.clone(),
                    4,
                    3,
                    color.stroke_width(1),
                ))
                .map_err(err)?;
            // A legend entry per agent only for a few agents; a swarm gets one for all.
            if n <= LEGEND_AGENTS {
                series
                    .label(format!("agent {i}"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 12, y)], color));
            } else if i == 0 {
                series
                    .label(format!("paths of the {n} agents"))
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 12, y)], color));
            }
            if let Some(last) = path.last() {
                chart
                    .draw_series(std::iter::once(Cross::new(
                        *last,
                        cross,
                        color.stroke_width(2),
                    )))
                    .map_err(err)?;
            }
        }
        // Snapshots: the recorded state nearest each chosen instant, labelled above its top
        // agent once all are drawn.
        let mut labels: Vec<(String, DVec2)> = Vec::new();
        let times: Vec<f64> = {
            let mut t: Vec<f64> = self.samples.iter().map(|s| s.t).collect();
            t.dedup();
            t
        };
        let mut shown: Vec<f64> = Vec::new();
        for &want in &self.snapshots {
            let Some(&t) = times
                .iter()
                .min_by(|a, b| (*a - want).abs().total_cmp(&(*b - want).abs()))
            else {
                continue;
            };
            // Instants past the horizon resolve to the last one: each is drawn once.
            if shown.contains(&t) {
                continue;
            }
            shown.push(t);
            // Samples are in time order, the N agents of an instant together.
            let first = self.samples.iter().position(|s| s.t == t).unwrap_or(0);
            let at: Vec<DVec2> = (0..n)
                .map(|i| {
                    self.samples
                        .get(first + i)
                        .filter(|s| s.t == t && s.agent == i)
                        .map_or(DVec2::NAN, |s| s.x)
                })
                .collect();
            for i in 0..n {
                for j in i + 1..n {
                    if at[i].distance(at[j]) < self.model.d_c {
                        chart
                            .draw_series(LineSeries::new(
                                [(at[i].x, at[i].y), (at[j].x, at[j].y)],
                                BLUE.stroke_width(1),
                            ))
                            .map_err(err)?;
                    }
                }
            }
            for (i, p) in at.iter().enumerate() {
                let color = AGENT_COLORS[i % AGENT_COLORS.len()];
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (p.x, p.y),
                        dot,
                        color.filled(),
                    )))
                    .map_err(err)?;
            }
            let top = at
                .iter()
                .fold(DVec2::new(f64::INFINITY, f64::NEG_INFINITY), |m, p| {
                    DVec2::new(m.x.min(p.x), m.y.max(p.y))
                });
            labels.push((format!("t = {}", tick(&t)), top));
        }
        draw_labels(&mut chart, &labels)?;
        legend(&mut chart, SeriesLabelPosition::LowerRight)
    }
}

/// Boxes [x0, y0, x1, y1] (pixels, y down) for labels of width w anchored at (x, y), each one
/// line high just above its anchor and lifted by whole lines until it overlaps no box before
/// it; with the lift of each.
fn stack_labels(anchors: &[(f64, f64, f64)], line: f64) -> Vec<([f64; 4], usize)> {
    let mut placed: Vec<([f64; 4], usize)> = Vec::new();
    for &(ax, ay, w) in anchors {
        let boxed = |lift: usize| {
            let y1 = ay - 6.0 - lift as f64 * line;
            [ax, y1 - line, ax + w, y1]
        };
        let overlaps = |c: [f64; 4]| {
            placed
                .iter()
                .any(|(b, _)| c[0] < b[2] && b[0] < c[2] && c[1] < b[3] && b[1] < c[3])
        };
        // Each earlier box blocks at most two consecutive lifts, so one of these is free.
        let lift = (0..=2 * anchors.len())
            .find(|&k| !overlaps(boxed(k)))
            .unwrap_or(0);
        placed.push((boxed(lift), lift));
    }
    placed
}

/// Draws each (text, anchor) label just above its anchor, moved up one line at a time until it
/// overlaps no label placed before it (with a leader line to its anchor when moved), so that
/// snapshots close together keep readable labels.
fn draw_labels<DB: DrawingBackend>(
    chart: &mut WorldChart<'_, DB>,
    labels: &[(String, DVec2)],
) -> std::result::Result<(), String> {
    const FONT_PX: f64 = 12.0;
    // DejaVu Sans averages about 0.6 em per character at this size.
    let width = |t: &str| 0.6 * FONT_PX * t.chars().count() as f64 + 4.0;
    let line = FONT_PX + 4.0;
    let (xr, yr) = (chart.x_range(), chart.y_range());
    let (px, py) = chart.plotting_area().get_pixel_range();
    let sx = (px.end - px.start) as f64 / (xr.end - xr.start);
    let sy = (py.end - py.start) as f64 / (yr.end - yr.start);
    let to_px = |p: DVec2| {
        (
            px.start as f64 + (p.x - xr.start) * sx,
            py.end as f64 - (p.y - yr.start) * sy,
        )
    };
    let to_data = |(x, y): (f64, f64)| {
        DVec2::new(
            xr.start + (x - px.start as f64) / sx,
            yr.start + (py.end as f64 - y) / sy,
        )
    };
    let anchors: Vec<(f64, f64, f64)> = labels
        .iter()
        .map(|(text, anchor)| {
            let (ax, ay) = to_px(*anchor);
            (ax, ay, width(text))
        })
        .collect();
    for ((text, anchor), (b, lift)) in labels.iter().zip(stack_labels(&anchors, line)) {
        let corner = to_data((b[0], b[1]));
        if lift > 0 {
            let foot = to_data((b[0] + 2.0, b[3]));
            chart
                .draw_series(LineSeries::new(
                    [(foot.x, foot.y), (anchor.x, anchor.y)],
                    RGBColor(120, 120, 120).stroke_width(1),
                ))
                .map_err(err)?;
        }
        chart
            .draw_series(std::iter::once(Text::new(
                text.clone(),
                (corner.x, corner.y),
                ("sans-serif", FONT_PX as u32).into_font(),
            )))
            .map_err(err)?;
    }
    Ok(())
}

/// Fig. 1: obstacles, Ω and Ω^ε, each agent's path, agents and communication edges at the
/// recorded states nearest `snapshots` (and the final time), final positions marked by crosses.
pub fn trajectories(
    model: &Model,
    samples: &[TrajectorySample],
    snapshots: &[f64],
) -> Result<Figure> {
    let mut snaps = snapshots.to_vec();
    if let Some(last) = samples.last() {
        snaps.push(last.t);
    }
    render(
        &Trajectories {
            model,
            samples,
            snapshots: snaps,
        },
        (900, 760),
    )
}

struct Connectivity<'a> {
    graph: &'a [GraphSample],
    chi: f64,
}

impl Plot for Connectivity<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let t1 = self.graph.last().map_or(1.0, |g| g.t).max(1e-9);
        let ymax = self
            .graph
            .iter()
            .map(|g| {
                let est = g.lambda2_estimate.map_or(0.0, |e| e.1);
                g.lambda2_binary.max(g.lambda2_weighted).max(est)
            })
            .filter(|v| v.is_finite())
            .fold(self.chi, f64::max)
            * 1.1
            + 1e-9;
        let mut chart = ChartBuilder::on(root)
            .caption("Algebraic connectivity λ2", ("sans-serif", 22))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(50)
            .build_cartesian_2d(axis(0.0, t1, "time")?, axis(0.0, ymax, "λ2 axis")?)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("t")
            .y_desc("λ2")
            .x_label_formatter(&tick)
            .y_label_formatter(&tick)
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(err)?;
        chart
            .draw_series(LineSeries::new(
                self.graph.iter().map(|g| (g.t, g.lambda2_binary)),
                BLUE.stroke_width(2),
            ))
            .map_err(err)?
            .label("λ2 of the binary graph")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], BLUE.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(
                self.graph.iter().map(|g| (g.t, g.lambda2_weighted)),
                RGBColor(230, 120, 20).stroke_width(2),
            ))
            .map_err(err)?
            .label("λ2 of the weighted Laplacian")
            .legend(|(x, y)| {
                PathElement::new(
                    vec![(x, y), (x + 14, y)],
                    RGBColor(230, 120, 20).stroke_width(2),
                )
            });
        // An estimated run: the smallest and largest of the agents' estimates of the weighted λ2.
        let est: Vec<(f64, (f64, f64))> = self
            .graph
            .iter()
            .filter_map(|g| g.lambda2_estimate.map(|e| (g.t, e)))
            .collect();
        if !est.is_empty() {
            let purple = RGBColor(148, 103, 189);
            chart
                .draw_series(LineSeries::new(
                    est.iter().map(|(t, e)| (*t, e.0)),
                    purple.stroke_width(1),
                ))
                .map_err(err)?
                .label("agents' λ2 estimates (min and max)")
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 14, y)], purple.stroke_width(1))
                });
            chart
                .draw_series(LineSeries::new(
                    est.iter().map(|(t, e)| (*t, e.1)),
                    purple.stroke_width(1),
                ))
                .map_err(err)?;
        }
        chart
            .draw_series(DashedLineSeries::new(
                [(0.0, self.chi), (t1, self.chi)],
                8,
                5,
                RED.stroke_width(1),
            ))
            .map_err(err)?
            .label(format!("χ = {}", self.chi))
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 14, y)], RED));
        legend(&mut chart, SeriesLabelPosition::MiddleRight)
    }
}

/// Fig. 2: λ2 of the binary graph over time, with the weighted λ2 and the threshold chi.
pub fn connectivity(graph: &[GraphSample], chi: f64) -> Result<Figure> {
    render(&Connectivity { graph, chi }, (900, 480))
}

struct Histogram<'a> {
    values: &'a [f64],
    title: &'a str,
    xlabel: &'a str,
}

impl Plot for Histogram<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let (lo, hi) = self
            .values
            .iter()
            .filter(|v| v.is_finite())
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                (a.min(*v), b.max(*v))
            });
        let range = if lo.is_finite() {
            axis(lo, hi, "histogram")?
        } else {
            0.0..1.0
        };
        let (lo, hi) = (range.start, range.end);
        let bins = ((self.values.len() as f64).sqrt().ceil() as usize).clamp(1, 40);
        let width = (hi - lo) / bins as f64;
        let mut counts = vec![0usize; bins];
        for v in self.values.iter().filter(|v| v.is_finite()) {
            counts[(((v - lo) / width) as usize).min(bins - 1)] += 1;
        }
        // Counts on an integer axis, so that its ticks are whole runs.
        let most = counts.iter().copied().max().unwrap_or(0).max(1) as u32;
        let top = most + most.div_ceil(10);
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 22))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(45)
            .build_cartesian_2d(lo..hi, 0u32..top)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(self.xlabel)
            .y_desc("runs")
            .x_label_formatter(&tick)
            .y_labels((top as usize + 1).min(11))
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(err)?;
        let fill = RGBColor(31, 119, 180);
        for (k, c) in counts.iter().enumerate() {
            let x0 = lo + k as f64 * width;
            let bar = [(x0, 0), (x0 + width, *c as u32)];
            chart
                .draw_series([
                    Rectangle::new(bar, fill.filled()),
                    Rectangle::new(bar, WHITE.stroke_width(1)),
                ])
                .map_err(err)?;
        }
        if self.values.is_empty() {
            chart
                .draw_series(std::iter::once(Text::new(
                    "no values",
                    (lo + 0.4 * (hi - lo), top / 2),
                    ("sans-serif", 18).into_font(),
                )))
                .map_err(err)?;
        }
        Ok(())
    }
}

/// A histogram of `values` (√n bins, at most 40).
pub fn histogram(values: &[f64], title: &str, xlabel: &str) -> Result<Figure> {
    render(
        &Histogram {
            values,
            title,
            xlabel,
        },
        (800, 480),
    )
}

struct Overlay<'a> {
    model: &'a Model,
    runs: usize,
    /// One polyline per (run, agent).
    paths: &'a [Vec<(f64, f64)>],
}

impl Plot for Overlay<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let pts = self.paths.iter().flatten().copied();
        let mut chart = world_chart(
            root,
            &format!("Paths of {} runs", self.runs),
            self.model,
            pts,
        )?;
        for (k, p) in self.paths.iter().enumerate() {
            let color = AGENT_COLORS[k % AGENT_COLORS.len()];
            chart
                .draw_series(LineSeries::new(
                    p.iter().copied(),
                    color.mix(0.35).stroke_width(1),
                ))
                .map_err(err)?;
        }
        Ok(())
    }
}

/// Every run's paths over the world (`paths`: one polyline per run and agent).
pub fn overlay(model: &Model, runs: usize, paths: &[Vec<(f64, f64)>]) -> Result<Figure> {
    render(&Overlay { model, runs, paths }, (900, 760))
}

/// One line of a sweep figure: its label and (grid position, value, low, high) per point.
pub struct SweepSeries {
    /// Legend label (the other keys' values and the controller).
    pub label: String,
    /// (index of the value on the axis, value, low end, high end of its bar).
    pub points: Vec<(usize, f64, f64, f64)>,
}

/// Tick labels of a grid axis: grid values sit at positions 0..n, labelled by their text, so a
/// log grid reads evenly spaced and a non-numeric value (a solver's name) has a place too.
fn grid_labels(values: &[String]) -> impl Fn(&f64) -> String + '_ {
    move |x: &f64| {
        let k = x.round();
        if (x - k).abs() < 1e-6 && k >= 0.0 && (k as usize) < values.len() {
            values[k as usize].clone()
        } else {
            String::new()
        }
    }
}

struct SweepCurve<'a> {
    title: &'a str,
    key: &'a str,
    ylabel: &'a str,
    values: &'a [String],
    series: &'a [SweepSeries],
    y: (f64, f64),
}

impl Plot for SweepCurve<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let n = self.values.len();
        let label = grid_labels(self.values);
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(55)
            .build_cartesian_2d(-0.5..(n as f64 - 0.5), axis(self.y.0, self.y.1, "y axis")?)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(self.key)
            .y_desc(self.ylabel)
            .x_labels(n + 1)
            .x_label_formatter(&label)
            .y_label_formatter(&tick)
            .disable_x_mesh()
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(err)?;
        let count = self.series.len().max(1) as f64;
        for (s, series) in self.series.iter().enumerate() {
            let color = AGENT_COLORS[s % AGENT_COLORS.len()];
            // Side by side within a grid position, so that bars of several lines stay apart.
            let dx = 0.3 * (s as f64 - (count - 1.0) / 2.0) / count;
            let at = |k: usize| k as f64 + dx;
            chart
                .draw_series(LineSeries::new(
                    series.points.iter().map(|p| (at(p.0), p.1)),
                    color.stroke_width(2),
                ))
                .map_err(err)?
                .label(series.label.as_str())
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 18, y)], color.stroke_width(2))
                });
            chart
                .draw_series(
                    series
                        .points
                        .iter()
                        .map(|p| ErrorBar::new_vertical(at(p.0), p.2, p.1, p.3, color.filled(), 8)),
                )
                .map_err(err)?;
        }
        if self.series.len() > 1 || self.series.iter().any(|s| !s.label.is_empty()) {
            legend(&mut chart, SeriesLabelPosition::MiddleRight)?;
        }
        Ok(())
    }
}

/// A swept quantity against the grid values of one key, one line per series with its bars.
pub fn sweep_curve(
    title: &str,
    key: &str,
    ylabel: &str,
    values: &[String],
    series: &[SweepSeries],
    y: (f64, f64),
) -> Result<Figure> {
    render(
        &SweepCurve {
            title,
            key,
            ylabel,
            values,
            series,
            y,
        },
        (900, 520),
    )
}

struct Heatmap<'a> {
    title: &'a str,
    keys: (&'a str, &'a str),
    values: (&'a [String], &'a [String]),
    /// Row-major over (first key, second key); None where a cell has no runs.
    cells: &'a [Option<f64>],
}

impl Plot for Heatmap<'_> {
    fn draw<DB: DrawingBackend>(
        &self,
        root: &DrawingArea<DB, Shift>,
    ) -> std::result::Result<(), String> {
        root.fill(&WHITE).map_err(err)?;
        let (nx, ny) = (self.values.0.len(), self.values.1.len());
        let (lx, ly) = (grid_labels(self.values.0), grid_labels(self.values.1));
        let mut chart = ChartBuilder::on(root)
            .caption(self.title, ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(70)
            .build_cartesian_2d(-0.5..(nx as f64 - 0.5), -0.5..(ny as f64 - 0.5))
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(self.keys.0)
            .y_desc(self.keys.1)
            .x_labels(nx + 1)
            .y_labels(ny + 1)
            .x_label_formatter(&lx)
            .y_label_formatter(&ly)
            .disable_mesh()
            .label_style(("sans-serif", 13))
            .draw()
            .map_err(err)?;
        // White (0) to blue (1); grey where a cell has no runs.
        let shade = |v: Option<f64>| match v {
            Some(v) => {
                let t = v.clamp(0.0, 1.0);
                let mix = |a: f64, b: f64| (a + t * (b - a)).round() as u8;
                RGBColor(mix(255.0, 31.0), mix(255.0, 119.0), mix(255.0, 180.0))
            }
            None => RGBColor(200, 200, 200),
        };
        for i in 0..nx {
            for j in 0..ny {
                let v = self.cells[i * ny + j];
                let (x, y) = (i as f64, j as f64);
                chart
                    .draw_series(std::iter::once(Rectangle::new(
                        [(x - 0.5, y - 0.5), (x + 0.5, y + 0.5)],
                        shade(v).filled(),
                    )))
                    .map_err(err)?;
                let text = v.map_or("-".to_string(), |v| format!("{:.0}%", 100.0 * v));
                let color = if v.unwrap_or(0.0) > 0.6 { WHITE } else { BLACK };
                chart
                    .draw_series(std::iter::once(Text::new(
                        text,
                        (x - 0.12, y),
                        ("sans-serif", 15).into_font().color(&color),
                    )))
                    .map_err(err)?;
            }
        }
        Ok(())
    }
}

/// A heatmap of a rate in [0, 1] over two keys' grid values (`cells` row-major, first key
/// outer), each cell labelled with its percentage.
pub fn heatmap(
    title: &str,
    keys: (&str, &str),
    values: (&[String], &[String]),
    cells: &[Option<f64>],
) -> Result<Figure> {
    render(
        &Heatmap {
            title,
            keys,
            values,
            cells,
        },
        (900, 640),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_read_without_spurious_decimals() {
        assert_eq!(tick(&464.0), "464");
        assert_eq!(tick(&0.30000000000000004), "0.3");
        assert_eq!(tick(&-1.5), "-1.5");
        assert_eq!(tick(&-0.0), "0");
        assert_eq!(tick(&2.5e-5), "0.000025");
    }

    #[test]
    fn snapshot_labels_close_together_are_stacked_apart() {
        // The paper run's labels t = 0, 50, 75, 250: the first three anchored within 40 px of
        // each other at nearly one height, as in Fig. 1.
        let anchors = [
            (100.0, 260.0, 40.0),
            (132.0, 261.0, 46.0),
            (150.0, 259.0, 46.0),
            (300.0, 230.0, 53.0),
        ];
        let boxes = stack_labels(&anchors, 16.0);
        for (a, (b, _)) in boxes.iter().enumerate() {
            for (c, _) in &boxes[a + 1..] {
                let apart = b[2] <= c[0] || c[2] <= b[0] || b[3] <= c[1] || c[3] <= b[1];
                assert!(apart, "{b:?} overlaps {c:?}");
            }
        }
        // The first and the lone label stay at their anchors; the second, on top of the first,
        // moves up (two lines: its anchor sits 1 px lower); the third clears the first sideways.
        let lifts: Vec<usize> = boxes.iter().map(|(_, l)| *l).collect();
        assert_eq!(lifts, [0, 2, 0, 0]);
    }
}
