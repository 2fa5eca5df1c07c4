//! Where a scenario comes from: the built-in `paper`, a generated swarm named by its generator
//! (`SHAPE:N[:K[:SEED]]`: `grid:100`, `grid:100:5` with 5 obstacles, `ring:40`,
//! `random:200:0:7`, the shapes and rules of `distcbf generate`), or a TOML file. A file named
//! like a generator is reached as `./grid:100`. Every command, the sweep's cells and the Python
//! package load scenarios through [`load`].

use crate::error::{Error, Result};
use crate::generate::{Shape, generate, to_file_text};
use crate::scenario::Scenario;

/// `s` as a count: digits only (`+5` would parse, and name a scenario `grid-5` that the user did
/// not write), within a u64.
pub fn count(s: &str) -> Option<u64> {
    s.bytes()
        .all(|b| b.is_ascii_digit())
        .then(|| s.parse().ok())
        .flatten()
}

/// A generator named on the command line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Generator {
    /// The start's shape.
    pub shape: Shape,
    /// Agents; `None` for a bare shape, which takes N from a sweep's `agents` axis.
    pub agents: Option<usize>,
    /// Obstacles.
    pub obstacles: usize,
    /// Seed of the random tree and the obstacles.
    pub seed: u64,
}

impl Generator {
    /// `name` as a generator: `Some` when its first `:`-separated part is a shape's name and it
    /// has a second part (`grid:100`), or is that name alone and `bare` allows it; an error when
    /// such a name has parts that are not whole numbers. Anything else is a file.
    pub fn parse(name: &str, bare: bool) -> Option<Result<Generator>> {
        let mut parts = name.split(':');
        let shape = match parts.next()? {
            "grid" => Shape::Grid,
            "ring" => Shape::Ring,
            "random" => Shape::Random,
            "swap" => Shape::Swap,
            "navigate" => Shape::Navigate,
            _ => return None,
        };
        let rest: Vec<&str> = parts.collect();
        if rest.is_empty() && !bare {
            return None;
        }
        let bad = |why: String| Error::BadOption {
            option: "--scenario".into(),
            why: format!("`{name}`: {why} (SHAPE:N[:K[:SEED]], or ./{name} for a file)"),
        };
        if rest.len() > 3 {
            return Some(Err(bad("too many parts".into())));
        }
        let whole = |s: &str, what: &str| {
            count(s).ok_or_else(|| {
                bad(format!(
                    "{what} `{s}` is not a whole number from 0 to {}",
                    u64::MAX
                ))
            })
        };
        let parsed = (|| {
            let agents = rest.first().map(|s| whole(s, "N")).transpose()?;
            let obstacles = rest.get(1).map(|s| whole(s, "K")).transpose()?.unwrap_or(0);
            let seed = rest
                .get(2)
                .map(|s| whole(s, "SEED"))
                .transpose()?
                .unwrap_or(0);
            let size = |v: u64| usize::try_from(v).map_err(|_| bad(format!("{v} is too large")));
            Ok(Generator {
                shape,
                agents: agents.map(size).transpose()?,
                obstacles: size(obstacles)?,
                seed,
            })
        })();
        Some(parsed)
    }

    /// This generator with `n` agents.
    pub fn with_agents(self, n: usize) -> Generator {
        Generator {
            agents: Some(n),
            ..self
        }
    }

    /// The generator as it is written on the command line: `grid:100`, `grid:100:5`,
    /// `random:200:0:7` (`grid:N` for a bare shape).
    pub fn spelled(&self) -> String {
        self.parts().join(":")
    }

    /// The scenario's name, and the default output directories' stem: the generator's parts
    /// joined by `-` (`grid-100`, `grid-100-5`, `random-200-0-7`).
    pub fn name(&self) -> String {
        self.parts().join("-")
    }

    /// The shape, N, and K and the seed where they are not zero (K where the seed is not).
    fn parts(&self) -> Vec<String> {
        let mut parts = vec![
            self.shape.name().to_string(),
            self.agents.map_or("N".into(), |n| n.to_string()),
        ];
        if self.obstacles > 0 || self.seed > 0 {
            parts.push(self.obstacles.to_string());
        }
        if self.seed > 0 {
            parts.push(self.seed.to_string());
        }
        parts
    }

    /// The generated scenario with `overrides` applied, validated.
    pub fn load(&self, overrides: &[String]) -> Result<Scenario> {
        let n = self.agents.ok_or_else(|| Error::BadOption {
            option: "--scenario".into(),
            why: format!(
                "`{}` names no agent count: write {}:N, or sweep it with --grid agents=…",
                self.shape.name(),
                self.shape.name()
            ),
        })?;
        // The generator's checks name `generate`'s options; here the user wrote the generator.
        let mut s = generate(self.shape, n, self.obstacles, self.seed).map_err(|e| match e {
            Error::BadOption { why, .. } => Error::BadOption {
                option: "--scenario".into(),
                why: format!("`{}`: {why}", self.spelled()),
            },
            e => e,
        })?;
        s.name = self.name();
        let text = to_file_text(&s, self.shape, self.seed, None);
        Scenario::from_toml_str(&text, &s.name, overrides)
    }
}

/// The scenario `name` names — `paper`, a generator (see [`Generator::parse`]) or a file — with
/// `overrides` applied, validated.
pub fn load(name: &str, overrides: &[String]) -> Result<Scenario> {
    match Generator::parse(name, false) {
        Some(g) => g?.load(overrides),
        None => match Generator::parse(name, true) {
            // A bare shape where no file is so named: the agent count is missing, not a file.
            Some(Ok(bare)) if !std::path::Path::new(name).exists() => bare.load(overrides),
            _ => Scenario::load(name, overrides),
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn generators_parse_and_files_stay_files() {
        let g = Generator::parse("grid:100:5", false).unwrap().unwrap();
        assert_eq!(
            (g.shape, g.agents, g.obstacles, g.seed),
            (Shape::Grid, Some(100), 5, 0)
        );
        assert_eq!(g.name(), "grid-100-5");
        let r = Generator::parse("random:200:0:7", false).unwrap().unwrap();
        assert_eq!(r.name(), "random-200-0-7");
        assert_eq!(
            Generator::parse("ring:40", false).unwrap().unwrap().name(),
            "ring-40"
        );
        for file in ["grid", "./grid:100", "grids:10", "paper", "x.toml"] {
            assert!(Generator::parse(file, false).is_none(), "{file}");
        }
        assert_eq!(
            Generator::parse("grid", true).unwrap().unwrap().agents,
            None
        );
        for bad in ["grid:x", "grid:10:1:2:3", "ring:-4", "grid:", "grid:+5"] {
            let e = Generator::parse(bad, false).unwrap().unwrap_err();
            assert!(e.to_string().contains("--scenario"), "{bad}: {e}");
        }
    }

    /// A generator loads what `distcbf generate` writes, under its own name, with overrides.
    #[test]
    fn a_generator_is_the_generated_file() {
        let s = load("grid:10", &["sim.horizon=5".into()]).unwrap();
        let g = generate(Shape::Grid, 10, 0, 0).unwrap();
        assert_eq!(s.name, "grid-10");
        assert_eq!(s.agents, g.agents);
        assert_eq!(s.params, g.params);
        assert_eq!(s.sim.horizon, 5.0);
        // A bare shape is a file outside a sweep; where there is none, the count is missing.
        assert_eq!(
            load("grid", &[]).unwrap_err().to_string(),
            "option --scenario: `grid` names no agent count: write grid:N, or sweep it with \
             --grid agents=…"
        );
    }
}
