//! `distcbf generate`: scenario files for swarms of any size, valid by construction.
//!
//! Every generated scenario keeps the paper's parameters but for chi, and its start passes the
//! start checks of a run:
//! - agents `grid` (a square grid of spacing 0.5), `ring` (a circle with neighbours 0.5 apart), or
//!   `random` (a random tree: each agent 0.35–0.6 from an earlier one, every pair at least
//!   d0 + 0.02 apart), all spacings inside the weight range R = d_c − eps_c, so the start is
//!   connected;
//! - Ω a disc of area 4·N·d0² (four times what N agents d0 apart need; radius at least 1) to the
//!   right of the start, its edge 1 + √K beyond the rightmost agent;
//! - K obstacles (radius 0.12–0.25) in the band between the start and Ω, each clear of every
//!   agent by d0 and of Ω and of each other;
//! - chi = min(0.1, ½·λ2(start)), λ2 of the start's weighted Laplacian: the paper's chi = 0.1 is a
//!   five-agent value (a 1,000-agent grid at spacing 0.5 starts at λ2 = 0.0034).
//!
//! Two shapes give every agent its own goal (`[nominal] kind = "goal"`, docs/maths.md §11), the
//! scenarios the safety-filter literature evaluates on:
//! - `swap`: the ring, each agent's goal the antipodal point (the classic symmetry and deadlock
//!   test); no obstacles.
//! - `navigate`: starts and goals in an L×L square (`--area`, default max(4, √N)) with K circular
//!   obstacles, the starts and the goals each drawn as a random tree of links 0.35–0.6 (a
//!   connected formation: uniform draws almost never are), obstacles clear of both by d0; chi
//!   from the smaller λ2 of the two formations, so that the goals are a valid state too.
//!
//! Ω stays in the file (the format requires it; a `goal` run does not use it): the disc over
//! the goals.

use crate::error::{Error, Result, Shown};
use crate::model::terms::Terms;
use crate::model::{Model, positions};
use crate::scenario::{AgentSpec, NominalKind, NominalSpec, ObstacleSpec, Scenario, Target};
use glam::DVec2;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The start shapes `generate` knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Shape {
    /// A square grid, spacing 0.5.
    Grid,
    /// A circle, neighbours 0.5 apart.
    Ring,
    /// A random tree of links 0.35–0.6 long.
    Random,
    /// The ring, each agent's goal the antipodal point.
    Swap,
    /// Starts and goals as random trees in an L×L square with obstacles.
    Navigate,
}

impl Shape {
    /// The shape's name, as `generate` and `--scenario SHAPE:N` take it.
    pub fn name(self) -> &'static str {
        match self {
            Shape::Grid => "grid",
            Shape::Ring => "ring",
            Shape::Random => "random",
            Shape::Swap => "swap",
            Shape::Navigate => "navigate",
        }
    }

    /// Whether each agent has its own goal.
    pub fn has_goals(self) -> bool {
        matches!(self, Shape::Swap | Shape::Navigate)
    }
}

/// Agents beyond this are refused. A grid of 10,000 agents runs at about a second a step on two
/// cores, its peak memory 68 MiB in `bench --scaling`. Generating 20,000 took 17 s for a grid
/// (mostly the cold λ2 solve behind chi); a random tree's placement compares each candidate with
/// the agents of the cells around it only.
pub const MAX_AGENTS: usize = 20_000;

/// Agents of a ring beyond this are refused. A ring's λ2 is repeated (λ2 = λ3) and small against
/// λ_max — (2π/N)² of it — so the sparse solve does not converge within its iterations and falls
/// back on the dense O(N³) decomposition: generating 1,000 agents takes 4.2 s, 2,000 took 140 s.
pub const MAX_RING_AGENTS: usize = 1_000;

impl Shape {
    /// The most agents this shape is generated with.
    pub fn max_agents(self) -> usize {
        match self {
            Shape::Ring | Shape::Swap => MAX_RING_AGENTS,
            Shape::Grid | Shape::Random | Shape::Navigate => MAX_AGENTS,
        }
    }
}
/// Spacing of the grid and the ring.
const SPACING: f64 = 0.5;

fn bad(option: &str, why: String) -> Error {
    Error::BadOption {
        option: option.into(),
        why,
    }
}

fn start(shape: Shape, n: usize, d0: f64, rng: &mut ChaCha8Rng) -> Result<Vec<DVec2>> {
    Ok(match shape {
        Shape::Grid => {
            let cols = (n as f64).sqrt().ceil() as usize;
            (0..n)
                .map(|k| DVec2::new((k % cols) as f64, (k / cols) as f64) * SPACING)
                .collect()
        }
        Shape::Ring | Shape::Swap => {
            // Neighbours SPACING apart along the chord.
            let r = SPACING / (2.0 * (std::f64::consts::PI / n as f64).sin());
            (0..n)
                .map(|k| r * DVec2::from_angle(k as f64 * std::f64::consts::TAU / n as f64))
                .collect()
        }
        Shape::Random | Shape::Navigate => {
            let apart = d0 + 0.02;
            crate::sample::random_tree(rng, n, DVec2::ZERO, 0.35..0.6, apart, 1000 * n).ok_or_else(
                || {
                    bad(
                        "--agents",
                        format!("could not place {n} agents as a random tree"),
                    )
                },
            )?
        }
    })
}

/// The scenario `shape` of `n` agents and `k` obstacles, drawn with `seed` (`navigate` in its
/// default area).
pub fn generate(shape: Shape, n: usize, k: usize, seed: u64) -> Result<Scenario> {
    generate_in(shape, n, k, seed, None)
}

/// The default side L of the `navigate` square.
pub fn default_area(n: usize) -> f64 {
    (n as f64).sqrt().max(4.0)
}

/// [`generate`] with the side of the `navigate` square (`None`: [`default_area`]; refused for
/// the other shapes).
pub fn generate_in(
    shape: Shape,
    n: usize,
    k: usize,
    seed: u64,
    area: Option<f64>,
) -> Result<Scenario> {
    if area.is_some() && shape != Shape::Navigate {
        return Err(bad(
            "--area",
            format!(
                "is the side of the navigate square; {} has none",
                shape.name()
            ),
        ));
    }
    if shape == Shape::Swap && k > 0 {
        return Err(bad(
            "--obstacles",
            format!("a swap has no obstacles (its agents cross the ring's centre), got {k}"),
        ));
    }
    let most = shape.max_agents();
    if !(2..=most).contains(&n) {
        let why = if shape == Shape::Ring && n > most {
            format!(
                "a ring takes from 2 to {most} agents, got {n}: its repeated, small λ2 is solved \
                 only by the dense O(N³) decomposition past that (2,000 agents take minutes); a \
                 grid or a random tree takes up to {MAX_AGENTS}"
            )
        } else {
            format!("the number of agents must be from 2 to {most}, got {n}")
        };
        return Err(bad("--agents", why));
    }
    if k > 10 * n {
        return Err(bad(
            "--obstacles",
            format!("at most 10 obstacles per agent ({}), got {k}", 10 * n),
        ));
    }
    if shape == Shape::Navigate {
        return navigate(n, k, seed, area.unwrap_or_else(|| default_area(n)));
    }
    let mut s = Scenario::paper();
    let d0 = s.params.d0;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let x = start(shape, n, d0, &mut rng)?;
    let (lo, hi) = x.iter().fold(
        (DVec2::splat(f64::INFINITY), DVec2::splat(f64::NEG_INFINITY)),
        |(a, b), p| (a.min(*p), b.max(*p)),
    );
    let mid_y = 0.5 * (lo.y + hi.y);
    let radius = (4.0 * n as f64 * d0 * d0 / std::f64::consts::PI)
        .sqrt()
        .max(1.0);
    // Room for the obstacles between the start and Ω: a band 1 + √K wide.
    let gap = 1.0 + (k as f64).sqrt();
    let center = DVec2::new(hi.x + gap + radius, mid_y);
    s.name = format!("{}-{n}", shape.name());
    s.agents = x
        .iter()
        .map(|p| AgentSpec {
            position: [p.x, p.y],
            goal: None,
        })
        .collect();
    let inv = 1.0 / (radius * radius);
    s.target = Target {
        sigma: [[inv, 0.0], [0.0, inv]],
        center: [center.x, center.y],
    };
    // Obstacles in the band between the start and Ω, across the start's height.
    let (x0, x1) = (hi.x + 0.3, center.x - radius - 0.3);
    let (y0, y1) = (lo.y - 0.5, hi.y + 0.5);
    let band = (DVec2::new(x0, y0), DVec2::new(x1, y1));
    let clear_of_omega = |c: DVec2, r: f64| c.distance(center) >= radius + r + 0.1;
    let obstacles = match x1 - x0 < 0.5 {
        true if k > 0 => Err(0),
        _ => place_obstacles(&mut rng, k, band, d0, &x, clear_of_omega),
    }
    .map_err(|placed| {
        bad(
            "--obstacles",
            format!("could place only {placed} of {k} obstacles clear of the start and of Ω"),
        )
    })?;
    s.obstacles = obstacles;
    if shape == Shape::Swap {
        // Each agent to the antipodal point of the ring (the ring is centred at the origin).
        let goals: Vec<DVec2> = x.iter().map(|p| -*p).collect();
        return finish_with_goals(s, &x, &goals);
    }
    let terms = Terms::evaluate(&Model::new(&s), &positions(&s));
    s.params.chi = (0.5 * terms.lambda2()).min(0.1);
    checked(s, &terms)
}

/// `s` validated, its start checked on `terms` (λ2 included; they do not depend on chi).
fn checked(s: Scenario, terms: &Terms) -> Result<Scenario> {
    s.validate()?;
    let violations = Model::new(&s).start_violations_with(&positions(&s), terms);
    if let Some(v) = violations.first() {
        return Err(Error::InvalidStart {
            why: format!("the generated start fails its own check: {v}"),
        });
    }
    Ok(s)
}

/// `s` with the starts `x`, each agent's goal from `goals`, the `goal` nominal control at its
/// defaults, Ω the disc over the goals, and chi = min(0.1, ½·λ2) of the smaller λ2 of the start
/// and of the goals (a valid state too, so that every agent can be at its goal at once).
fn finish_with_goals(mut s: Scenario, x: &[DVec2], goals: &[DVec2]) -> Result<Scenario> {
    s.agents = x
        .iter()
        .zip(goals)
        .map(|(p, g)| AgentSpec {
            position: [p.x, p.y],
            goal: Some([g.x, g.y]),
        })
        .collect();
    s.nominal = Some(NominalSpec {
        kind: NominalKind::Goal,
        gain: None,
        max_speed: None,
        radius: None,
    });
    let centre = goals.iter().sum::<DVec2>() / goals.len() as f64;
    let r = goals.iter().map(|g| g.distance(centre)).fold(1.0, f64::max);
    s.target = Target {
        sigma: [[1.0 / (r * r), 0.0], [0.0, 1.0 / (r * r)]],
        center: [centre.x, centre.y],
    };
    let model = Model::new(&s);
    let terms = Terms::evaluate(&model, x);
    let at_goals = Terms::evaluate(&model, goals);
    s.params.chi = (0.5 * terms.lambda2().min(at_goals.lambda2())).min(0.1);
    let goal_faults = Model::new(&s).start_violations_with(goals, &at_goals);
    if let Some(v) = goal_faults.first() {
        return Err(Error::InvalidStart {
            why: format!("the generated goals fail the start's check: {v}"),
        });
    }
    checked(s, &terms)
}

/// `k` obstacles of radius 0.12–0.25, centres drawn uniformly in the box `area` (lower-left,
/// upper-right), each clear of every point of `clear_of` and of the others by d0 and where
/// `room(centre, radius)` holds; the count placed when 10,000·k draws have not placed them all.
fn place_obstacles(
    rng: &mut ChaCha8Rng,
    k: usize,
    area: (DVec2, DVec2),
    d0: f64,
    clear_of: &[DVec2],
    room: impl Fn(DVec2, f64) -> bool,
) -> std::result::Result<Vec<ObstacleSpec>, usize> {
    let (lo, hi) = area;
    let mut obstacles: Vec<ObstacleSpec> = Vec::new();
    let mut tries = 0;
    while obstacles.len() < k {
        tries += 1;
        if tries > 10_000 * k {
            return Err(obstacles.len());
        }
        let r: f64 = rng.random_range(0.12..0.25);
        let c = DVec2::new(rng.random_range(lo.x..hi.x), rng.random_range(lo.y..hi.y));
        let clear = clear_of.iter().all(|p| p.distance(c) >= r + d0)
            && room(c, r)
            && obstacles
                .iter()
                .all(|o| c.distance(DVec2::from(o.center)) >= r + o.radius + d0);
        if clear {
            obstacles.push(ObstacleSpec {
                center: [c.x, c.y],
                radius: r,
            });
        }
    }
    Ok(obstacles)
}

/// Draws a random tree of `n` agents, d0 + 0.02 apart, inside the square [0, l]²: from a root
/// drawn in the square, redrawn (tree and root) until every agent lies inside.
fn tree_in_square(rng: &mut ChaCha8Rng, n: usize, d0: f64, l: f64) -> Option<Vec<DVec2>> {
    let apart = d0 + 0.02;
    (0..200).find_map(|_| {
        let root = DVec2::new(rng.random_range(0.0..l), rng.random_range(0.0..l));
        let x = crate::sample::random_tree(rng, n, root, 0.35..0.6, apart, 1000 * n)?;
        x.iter()
            .all(|p| p.cmpge(DVec2::ZERO).all() && p.cmple(DVec2::splat(l)).all())
            .then_some(x)
    })
}

/// The `navigate` scenario: see the module documentation.
fn navigate(n: usize, k: usize, seed: u64, l: f64) -> Result<Scenario> {
    if !(l.is_finite() && l > 0.0) {
        return Err(bad(
            "--area",
            format!("must be a positive number, got {}", Shown(l)),
        ));
    }
    let mut s = Scenario::paper();
    let d0 = s.params.d0;
    // A coordinate up to l carries a rounding of up to l·ε: at this side 2.2e-7, within a
    // millionth of the spacing d0 = 0.3 that the starts and the goals are checked against
    // (1e-6·d0/ε = 1.35e9).
    const WIDEST: f64 = 1e9;
    if l > WIDEST {
        return Err(bad(
            "--area",
            format!(
                "must be at most {} (coordinates beyond it are rounded by more than a millionth \
                 of the agents' spacing d0 = {}), got {}",
                Shown(WIDEST),
                Shown(d0),
                Shown(l)
            ),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let side = Shown(l);
    let no_room = || {
        bad(
            "--area",
            format!("could not place {n} agents as a random tree inside a {side}×{side} square"),
        )
    };
    let x = tree_in_square(&mut rng, n, d0, l).ok_or_else(no_room)?;
    let goals = tree_in_square(&mut rng, n, d0, l).ok_or_else(no_room)?;
    let square = (DVec2::ZERO, DVec2::splat(l));
    let both: Vec<DVec2> = x.iter().chain(&goals).copied().collect();
    let obstacles =
        place_obstacles(&mut rng, k, square, d0, &both, |_, _| true).map_err(|placed| {
            bad(
                "--obstacles",
                format!(
                    "could place only {placed} of {k} obstacles in the {side}×{side} square clear \
                     of the starts and the goals"
                ),
            )
        })?;
    s.name = format!("navigate-{n}");
    s.obstacles = obstacles;
    finish_with_goals(s, &x, &goals)
}

/// The scenario as a TOML file with a header saying how it was generated (`area`: the
/// `navigate` square's side as asked for).
pub fn to_file_text(s: &Scenario, shape: Shape, seed: u64, area: Option<f64>) -> String {
    let area = area.map_or(String::new(), |l| format!(" --area {l}"));
    let rest = if shape.has_goals() {
        "chi = min(0.1, λ2/2) of the start and of the goals"
    } else {
        "chi = min(0.1, λ2(start)/2)"
    };
    let omega = if shape.has_goals() {
        "Ω the disc over the goals (unused: each agent has its own goal)"
    } else {
        "Ω a disc of area 4·N·d0²"
    };
    format!(
        "# distcbf generate {} --agents {} --obstacles {}{area} --seed {seed}: the paper's \
         parameters,\n# {rest} = {}, {omega}.\n{}",
        shape.name(),
        s.agents.len(),
        s.obstacles.len(),
        s.params.chi,
        s.to_toml()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shape_gives_a_valid_connected_start() {
        for shape in [Shape::Grid, Shape::Ring, Shape::Random] {
            for (n, k) in [(2, 0), (5, 3), (40, 10), (300, 20)] {
                let s = generate(shape, n, k, 7).unwrap();
                assert_eq!((s.agents.len(), s.obstacles.len()), (n, k));
                let model = Model::new(&s);
                let x = positions(&s);
                assert!(model.start_violations(&x).is_empty(), "{shape:?} {n}");
                let l2 = crate::model::terms::laplacian_spectrum(
                    &crate::model::terms::weight_matrix(&model, &x),
                    n,
                )
                .lambda2;
                assert!(
                    s.params.chi < l2 && s.params.chi > 0.0,
                    "{shape:?} {n}: {l2}"
                );
                // Ω holds the agents d0 apart: its area is four times N·d0².
                let r2 = 1.0 / s.target.sigma[0][0];
                assert!(std::f64::consts::PI * r2 >= 4.0 * n as f64 * 0.09 - 1e-9);
                // Reading the file back gives the same scenario.
                let text = to_file_text(&s, shape, 7, None);
                assert_eq!(Scenario::from_toml_str(&text, "g", &[]).unwrap(), s);
            }
        }
    }

    /// `swap` and `navigate`: every agent has a goal, the goals are a valid state too (d0
    /// apart, clear of the obstacles, λ2 above chi), the swap's goals are antipodal and the
    /// navigate formations inside their square; the file reads back the same.
    #[test]
    fn goal_shapes_give_valid_starts_and_valid_goals() {
        for (shape, n, k, area) in [
            (Shape::Swap, 8, 0, None),
            (Shape::Swap, 40, 0, None),
            (Shape::Navigate, 16, 4, None),
            (Shape::Navigate, 50, 10, Some(9.0)),
        ] {
            let s = generate_in(shape, n, k, 3, area).unwrap();
            assert_eq!((s.agents.len(), s.obstacles.len()), (n, k));
            assert_eq!(s.nominal_kind(), NominalKind::Goal);
            let model = Model::new(&s);
            let goals: Vec<DVec2> = s.agents.iter().map(|a| a.goal.unwrap().into()).collect();
            for x in [positions(&s), goals.clone()] {
                assert!(model.start_violations(&x).is_empty(), "{shape:?} {n}");
            }
            if shape == Shape::Swap {
                for (a, g) in s.agents.iter().zip(&goals) {
                    assert_eq!(*g, -DVec2::from(a.position));
                }
            } else {
                let l = area.unwrap_or_else(|| default_area(n));
                let inside =
                    |p: &DVec2| p.cmpge(DVec2::ZERO).all() && p.cmple(DVec2::splat(l)).all();
                assert!(positions(&s).iter().chain(&goals).all(inside), "{shape:?}");
            }
            let text = to_file_text(&s, shape, 3, area);
            assert_eq!(Scenario::from_toml_str(&text, "g", &[]).unwrap(), s);
        }
        let refused = |r: Result<Scenario>, says: &str| {
            let e = r.unwrap_err().to_string();
            assert!(e.contains(says), "{e}");
        };
        refused(generate_in(Shape::Grid, 9, 0, 0, Some(5.0)), "--area");
        refused(generate(Shape::Swap, 8, 2, 0), "a swap has no obstacles");
        refused(
            generate_in(Shape::Navigate, 200, 0, 0, Some(2.0)),
            "inside a 2×2 square",
        );
    }

    #[test]
    fn a_random_tree_keeps_every_pair_apart_by_its_cells() {
        // The cell grid sees every agent within d0 + 0.02 of a candidate: no pair is closer, on
        // trees large enough that most agents lie outside a candidate's cells.
        for seed in 0..3 {
            let s = generate(Shape::Random, 2000, 0, seed).unwrap();
            let x = positions(&s);
            let close = crate::model::neighbours::pairs_within(&x, s.params.d0 + 0.02);
            assert!(
                close.is_empty(),
                "seed {seed}: {} pairs too close",
                close.len()
            );
        }
    }

    #[test]
    fn a_thousand_agent_grid_starts_at_the_lambda2_the_docs_state() {
        let s = generate(Shape::Grid, 1000, 0, 0).unwrap();
        // chi = λ2/2 = 0.0017: λ2 = 0.0034 for a 32×32 grid of weight-0.29 links less 24 agents.
        assert!(
            s.params.chi > 0.001 && s.params.chi < 0.002,
            "{}",
            s.params.chi
        );
    }
}
