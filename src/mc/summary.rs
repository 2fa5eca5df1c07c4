//! The statistics of a batch: quantiles, Wilson intervals, `summary.json`.

use super::store::Rows;
use crate::error::Result;
use crate::output::write_atomic;
use serde::Serialize;
use std::path::Path;

/// A quantile by linear interpolation between order statistics (`q` in [0, 1]); None if empty.
pub fn quantile(sorted: &[f64], q: f64) -> Option<f64> {
    if sorted.is_empty() {
        return None;
    }
    let pos = q * (sorted.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = pos.ceil() as usize;
    Some(sorted[lo] + (sorted[hi] - sorted[lo]) * (pos - lo as f64))
}

/// The Wilson score interval at 95% (z = 1.959964) for `successes` of `n`.
pub fn wilson95(successes: usize, n: usize) -> Option<(f64, f64)> {
    if n == 0 {
        return None;
    }
    let z = 1.959_963_984_540_054;
    let n = n as f64;
    let p = successes as f64 / n;
    let z2 = z * z;
    let denom = 1.0 + z2 / n;
    let center = (p + z2 / (2.0 * n)) / denom;
    let half = z / denom * (p * (1.0 - p) / n + z2 / (4.0 * n * n)).sqrt();
    Some(((center - half).max(0.0), (center + half).min(1.0)))
}

/// Statistics of one column.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Quantiles {
    /// Values counted.
    pub count: usize,
    /// Smallest.
    pub min: Option<f64>,
    /// 5th percentile.
    pub p05: Option<f64>,
    /// 25th percentile.
    pub p25: Option<f64>,
    /// Median.
    pub median: Option<f64>,
    /// 75th percentile.
    pub p75: Option<f64>,
    /// 90th percentile.
    pub p90: Option<f64>,
    /// 95th percentile.
    pub p95: Option<f64>,
    /// Largest.
    pub max: Option<f64>,
}

impl Quantiles {
    /// The quantiles of `values` (non-numbers left out).
    pub fn of(values: &[&str]) -> Quantiles {
        let mut v: Vec<f64> = values.iter().filter_map(|s| s.parse().ok()).collect();
        v.sort_by(f64::total_cmp);
        Quantiles {
            count: v.len(),
            min: quantile(&v, 0.0),
            p05: quantile(&v, 0.05),
            p25: quantile(&v, 0.25),
            median: quantile(&v, 0.5),
            p75: quantile(&v, 0.75),
            p90: quantile(&v, 0.9),
            p95: quantile(&v, 0.95),
            max: quantile(&v, 1.0),
        }
    }
}

/// The per-agent metrics of a batch, aggregated two ways.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AgentSummary {
    /// How `pooled` aggregates.
    pub aggregation: &'static str,
    /// Fraction of all agents of all finished runs that were safe, reached, succeeded.
    pub pooled: Option<AgentFractions>,
    /// The per-run fractions' distribution.
    pub per_run_safe: Quantiles,
    /// The per-run fractions of agents that reached Ω.
    pub per_run_reached: Quantiles,
    /// The per-run fractions of agents that succeeded (safe and reached).
    pub per_run_succeeded: Quantiles,
}

/// Fractions of agents.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AgentFractions {
    /// Never within d0 of another agent nor inside an obstacle.
    pub safe: f64,
    /// In Ω from some time on to the end.
    pub reached: f64,
    /// Both.
    pub succeeded: f64,
}

impl AgentSummary {
    fn of(rows: &Rows) -> AgentSummary {
        let column = |name: &str| -> Vec<f64> {
            rows.column(name)
                .iter()
                .filter_map(|s| s.parse().ok())
                .collect()
        };
        // Every run of a batch has the same N, so the fraction of all agents over all runs is
        // the mean of the runs' fractions.
        let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
        let (safe, reached, succeeded) = (
            column("agents_safe"),
            column("agents_reached"),
            column("agents_succeeded"),
        );
        let pooled = match (mean(&safe), mean(&reached), mean(&succeeded)) {
            (Some(safe), Some(reached), Some(succeeded)) => Some(AgentFractions {
                safe,
                reached,
                succeeded,
            }),
            _ => None,
        };
        AgentSummary {
            aggregation: "pooled: per agent over all finished runs; per_run_*: the distribution \
                          of each run's fraction of its agents",
            pooled,
            per_run_safe: Quantiles::of(&rows.column("agents_safe")),
            per_run_reached: Quantiles::of(&rows.column("agents_reached")),
            per_run_succeeded: Quantiles::of(&rows.column("agents_succeeded")),
        }
    }
}

/// `summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    /// Runs in the directory.
    pub runs: usize,
    /// Runs that reached Ω, stayed safe and connected.
    pub successes: usize,
    /// successes / runs.
    pub success_rate: Option<f64>,
    /// Wilson 95% interval of the success rate.
    pub success_wilson95: Option<(f64, f64)>,
    /// Fraction of runs that were unsafe.
    pub unsafe_rate: Option<f64>,
    /// Fraction of runs that lost connectivity.
    pub disconnected_rate: Option<f64>,
    /// Fraction of runs that did not reach Ω.
    pub not_reached_rate: Option<f64>,
    /// Fraction of runs with any relaxed QP (CLF or safety).
    pub relaxed_rate: Option<f64>,
    /// Fraction of runs with a safety-relaxed QP.
    pub safety_relaxed_rate: Option<f64>,
    /// Runs that ended in an error (status `diverged` or `failed`), and their fractions.
    pub diverged: usize,
    /// Runs whose status is `failed`.
    pub failed: usize,
    /// diverged / runs.
    pub diverged_rate: Option<f64>,
    /// failed / runs.
    pub failed_rate: Option<f64>,
    /// Reach time over the runs that reached.
    pub reach_time: Quantiles,
    /// Closest pair distance over runs.
    pub min_pair_distance: Quantiles,
    /// Obstacle clearance over runs.
    pub min_obstacle_clearance: Quantiles,
    /// Largest gap to the centralized controller over the runs that measured it (`--gap`).
    pub max_gap_to_centralized: Quantiles,
    /// Largest error of the agents' λ2 estimates over the runs that estimated it.
    pub max_lambda2_estimate_error: Quantiles,
    /// Runs with a step where an agent's estimate held its connectivity barrier while λ2 < chi.
    pub lambda2_estimate_false_safe_runs: usize,
    /// The per-agent metrics (safe, reached, succeeded), per agent over all runs and per run.
    pub agents: AgentSummary,
    /// Each run's mean rounds a clamping step, over the runs under `clamp` (none under
    /// `relax`), as the two below.
    pub clamp_rounds_mean: Quantiles,
    /// Each run's most rounds in one step.
    pub clamp_rounds_max: Quantiles,
    /// Each run's local QPs solved again by its cascades.
    pub clamp_qps_solved_again: Quantiles,
    /// Runs in which some agent was deadlocked, and the deadlocked agents over all runs.
    pub deadlocked_runs: usize,
    /// Deadlocked agents summed over the runs.
    pub deadlocked_agents: usize,
    /// Rejected draws over all runs.
    pub redraws: usize,
    /// Whether every run of the batch is in (false after `merge --allow-partial` with runs
    /// missing).
    pub complete: bool,
    /// The runs a partial merge did not have.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub missing_runs: Vec<usize>,
    /// Schema, version, commit and CPU features of the build that wrote it.
    pub provenance: serde_json::Value,
}

impl Summary {
    /// The summary of a directory's rows.
    pub fn of(rows: &Rows) -> Summary {
        let n = rows.runs.len();
        // A column missing from a foreign runs.csv counts as false / 0 in every row; a run that
        // ended in an error has no flags (neither true nor false: it is counted by its status).
        let flag = |name: &str, value: &str| {
            let mut v: Vec<bool> = rows.column(name).iter().map(|s| *s == value).collect();
            v.resize(n, value == "false");
            v
        };
        let mut status: Vec<&str> = rows.column("status");
        status.resize(n, "ok");
        let diverged = status.iter().filter(|s| **s == "diverged").count();
        let failed = status.iter().filter(|s| **s == "failed").count();
        let count = |name: &str| {
            let mut v: Vec<usize> = rows
                .column(name)
                .iter()
                .map(|s| s.parse().unwrap_or(0))
                .collect();
            v.resize(n, 0);
            v
        };
        let (safe, conn, reached) = (
            flag("safe", "true"),
            flag("connected", "true"),
            flag("reached", "true"),
        );
        let (unsafe_, disconnected, not_reached) = (
            flag("safe", "false"),
            flag("connected", "false"),
            flag("reached", "false"),
        );
        let clf = count("clf_relaxed");
        let saf = count("safety_relaxed");
        let successes = (0..n).filter(|&i| safe[i] && conn[i] && reached[i]).count();
        let rate = |k: usize| (n > 0).then(|| k as f64 / n as f64);
        Summary {
            runs: n,
            successes,
            success_rate: rate(successes),
            success_wilson95: wilson95(successes, n),
            unsafe_rate: rate(unsafe_.iter().filter(|s| **s).count()),
            disconnected_rate: rate(disconnected.iter().filter(|s| **s).count()),
            not_reached_rate: rate(not_reached.iter().filter(|s| **s).count()),
            diverged,
            failed,
            diverged_rate: rate(diverged),
            failed_rate: rate(failed),
            relaxed_rate: rate((0..n).filter(|&i| clf[i] + saf[i] > 0).count()),
            safety_relaxed_rate: rate(saf.iter().filter(|s| **s > 0).count()),
            reach_time: Quantiles::of(&rows.column("reach_time")),
            min_pair_distance: Quantiles::of(&rows.column("min_pair_distance")),
            min_obstacle_clearance: Quantiles::of(&rows.column("min_obstacle_clearance")),
            max_gap_to_centralized: Quantiles::of(&rows.column("max_gap_to_centralized")),
            max_lambda2_estimate_error: Quantiles::of(&rows.column("max_lambda2_estimate_error")),
            lambda2_estimate_false_safe_runs: count("lambda2_estimate_false_safe")
                .iter()
                .filter(|c| **c > 0)
                .count(),
            agents: AgentSummary::of(rows),
            clamp_rounds_mean: Quantiles::of(&rows.column("clamp_rounds_mean")),
            clamp_rounds_max: Quantiles::of(&rows.column("clamp_rounds_max")),
            clamp_qps_solved_again: Quantiles::of(&rows.column("clamp_qps_solved_again")),
            deadlocked_runs: count("deadlocked_agents")
                .iter()
                .filter(|c| **c > 0)
                .count(),
            deadlocked_agents: count("deadlocked_agents").iter().sum(),
            redraws: count("redraws").iter().sum(),
            complete: rows.missing.is_empty(),
            missing_runs: rows.missing.clone(),
            provenance: crate::output::provenance(),
        }
    }

    /// The summary as a printed table.
    pub fn table(&self) -> String {
        let pct = |r: Option<f64>| r.map_or("-".to_string(), |r| format!("{:.1}%", 100.0 * r));
        let num = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{v:.4}"));
        let mut s = format!("runs {}\n", self.runs);
        // No runs, no interval: `-` as for the other rates.
        let wilson = self.success_wilson95.map_or("-".to_string(), |(lo, hi)| {
            format!("{}–{}", pct(Some(lo)), pct(Some(hi)))
        });
        s += &format!(
            "success (reached, safe, connected)  {} of {} = {}  (Wilson 95%: {wilson})\n",
            self.successes,
            self.runs,
            pct(self.success_rate),
        );
        s += &format!(
            "failures: unsafe {}, disconnected {}, not reached {}; runs with relaxed QPs {} (safety {})\n",
            pct(self.unsafe_rate),
            pct(self.disconnected_rate),
            pct(self.not_reached_rate),
            pct(self.relaxed_rate),
            pct(self.safety_relaxed_rate)
        );
        for (name, q) in [
            ("reach time", &self.reach_time),
            ("closest pair", &self.min_pair_distance),
            ("clearance", &self.min_obstacle_clearance),
            ("gap", &self.max_gap_to_centralized),
            ("λ2 estimate error", &self.max_lambda2_estimate_error),
        ]
        .into_iter()
        .filter(|(name, q)| {
            matches!(*name, "reach time" | "closest pair" | "clearance") || q.count > 0
        }) {
            s += &format!(
                "{name:<13} min {}  median {}  p90 {}  max {}  (p05 {}, p95 {}; {} values)\n",
                num(q.min),
                num(q.median),
                num(q.p90),
                num(q.max),
                num(q.p05),
                num(q.p95),
                q.count
            );
        }
        if self.diverged + self.failed > 0 {
            s += &format!(
                "runs that ended in an error: {} diverged, {} failed (see the status and error \
                 columns of runs.csv)\n",
                self.diverged, self.failed
            );
        }
        if self.max_lambda2_estimate_error.count > 0 {
            s += &format!(
                "runs where an agent's λ2 estimate held its connectivity barrier while λ2 < chi: {}\n",
                self.lambda2_estimate_false_safe_runs
            );
        }
        s += &format!("redraws {}\n", self.redraws);
        if !self.complete {
            s += &format!(
                "INCOMPLETE: {} runs of the batch are missing ({})\n",
                self.missing_runs.len(),
                describe_indices(&self.missing_runs)
            );
        }
        s
    }
}

/// Run indices as text: ranges joined (`0-3, 7, 9-11`).
pub(super) fn describe_indices(indices: &[usize]) -> String {
    let mut parts: Vec<String> = Vec::new();
    let mut k = 0;
    while k < indices.len() {
        let start = indices[k];
        let mut end = start;
        while k + 1 < indices.len() && indices[k + 1] == end + 1 {
            k += 1;
            end = indices[k];
        }
        parts.push(if start == end {
            start.to_string()
        } else {
            format!("{start}-{end}")
        });
        k += 1;
    }
    parts.join(", ")
}

/// Writes `summary.json` of the rows.
pub fn write_summary(dir: &Path, rows: &Rows) -> Result<Summary> {
    let summary = Summary::of(rows);
    let text = serde_json::to_string_pretty(&summary).expect("summary serializes") + "\n";
    write_atomic(&dir.join("summary.json"), text.as_bytes())?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wilson_interval_matches_the_known_value() {
        // 8 of 10 at 95%: (0.4902, 0.9433) (Wilson 1927; e.g. Newcombe 1998, Table I method 3).
        let (lo, hi) = wilson95(8, 10).unwrap();
        assert!((lo - 0.4902).abs() < 5e-5, "{lo}");
        assert!((hi - 0.9433).abs() < 5e-5, "{hi}");
        let (lo, hi) = wilson95(0, 10).unwrap();
        assert_eq!(lo, 0.0);
        assert!((hi - 0.2775).abs() < 5e-5, "{hi}");
        assert_eq!(wilson95(0, 0), None);
    }

    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        let v = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert_eq!(quantile(&v, 0.5), Some(3.0));
        assert_eq!(quantile(&v, 0.9), Some(4.6));
        assert_eq!(quantile(&v, 0.0), Some(1.0));
        assert_eq!(quantile(&[], 0.5), None);
    }

    #[test]
    fn summary_of_hand_made_rows() {
        let mut rows = Rows {
            header: [
                "index",
                "redraws",
                "safe",
                "connected",
                "reached",
                "reach_time",
                "min_pair_distance",
                "min_obstacle_clearance",
                "clf_relaxed",
                "safety_relaxed",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
            ..Rows::default()
        };
        let data = [
            ("true", "true", "true", "10", "0.30", "0.01", "0", "0"),
            ("true", "true", "true", "20", "0.31", "0.02", "2", "0"),
            ("false", "true", "true", "30", "0.25", "0.00", "0", "1"),
            ("true", "false", "false", "", "0.32", "0.05", "0", "0"),
        ];
        for (i, d) in data.iter().enumerate() {
            rows.runs.insert(
                i,
                [
                    i.to_string(),
                    "1".into(),
                    d.0.into(),
                    d.1.into(),
                    d.2.into(),
                    d.3.into(),
                    d.4.into(),
                    d.5.into(),
                    d.6.into(),
                    d.7.into(),
                ]
                .to_vec(),
            );
        }
        let s = Summary::of(&rows);
        assert_eq!((s.runs, s.successes), (4, 2));
        assert_eq!(s.success_rate, Some(0.5));
        assert_eq!(s.unsafe_rate, Some(0.25));
        assert_eq!(s.disconnected_rate, Some(0.25));
        assert_eq!(s.not_reached_rate, Some(0.25));
        assert_eq!(s.relaxed_rate, Some(0.5));
        assert_eq!(s.safety_relaxed_rate, Some(0.25));
        assert_eq!(s.reach_time.count, 3);
        assert_eq!(s.reach_time.median, Some(20.0));
        assert_eq!(s.reach_time.max, Some(30.0));
        assert_eq!(s.min_pair_distance.min, Some(0.25));
        assert_eq!(s.redraws, 4);
        let (lo, hi) = s.success_wilson95.unwrap();
        assert!(lo < 0.5 && hi > 0.5);
        assert!(
            s.table()
                .contains("2 of 4 = 50.0%  (Wilson 95%: 15.0%–85.0%)")
        );
    }

    #[test]
    fn a_batch_without_runs_prints_no_interval() {
        // A batch of no runs (`--runs 0`, or a shard that owns none) has no rate to bound.
        let table = Summary::of(&Rows::default()).table();
        assert!(table.contains("0 of 0 = -  (Wilson 95%: -)"), "{table}");
        assert!(!table.contains("NaN"), "{table}");
    }
}
