//! Seconds per phase of a closed loop: the one timer every backend, `bench` and the device's
//! batch of buffers keep, and the shape `bench.json` reports.

use serde::Serialize;
use std::ops::{AddAssign, Sub};

/// Seconds spent in each phase of a closed loop (the phases a backend does not have stay 0).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PhaseSeconds {
    /// Terms and rows at the frozen state.
    pub terms: f64,
    /// The fast substeps (on the GPU: the fast step and the QP rows).
    pub fast: f64,
    /// Mapping and copying results back from the device.
    pub readback: f64,
    /// The local (or centralized) QPs.
    pub qp: f64,
    /// Writing positions to the device.
    pub upload: f64,
    /// Everything else: the plant step, the metrics and recording.
    #[serde(rename = "other")]
    pub plant: f64,
}

impl PhaseSeconds {
    /// The sum of the phases.
    pub fn total(&self) -> f64 {
        self.upload + self.terms + self.fast + self.readback + self.qp + self.plant
    }

    /// Every phase times `factor`.
    pub fn scaled(&self, factor: f64) -> PhaseSeconds {
        self.map2(&PhaseSeconds::default(), |a, _| a * factor)
    }

    /// Phase by phase, `f(self's, other's)`.
    fn map2(&self, other: &PhaseSeconds, f: impl Fn(f64, f64) -> f64) -> PhaseSeconds {
        PhaseSeconds {
            terms: f(self.terms, other.terms),
            fast: f(self.fast, other.fast),
            readback: f(self.readback, other.readback),
            qp: f(self.qp, other.qp),
            upload: f(self.upload, other.upload),
            plant: f(self.plant, other.plant),
        }
    }
}

impl AddAssign for PhaseSeconds {
    fn add_assign(&mut self, other: PhaseSeconds) {
        *self = self.map2(&other, |a, b| a + b);
    }
}

impl Sub for PhaseSeconds {
    type Output = PhaseSeconds;

    /// Phase by phase: the seconds between two readings of one timer.
    fn sub(self, other: PhaseSeconds) -> PhaseSeconds {
        self.map2(&other, |a, b| a - b)
    }
}

impl std::iter::Sum for PhaseSeconds {
    /// Phase by phase, over several runs.
    fn sum<I: Iterator<Item = PhaseSeconds>>(iter: I) -> PhaseSeconds {
        iter.fold(PhaseSeconds::default(), |mut a, b| {
            a += b;
            a
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn phases_add_subtract_scale_and_serialize_as_bench_reports_them() {
        let a = PhaseSeconds {
            terms: 1.0,
            fast: 2.0,
            readback: 3.0,
            qp: 4.0,
            upload: 5.0,
            plant: 6.0,
        };
        let sum: PhaseSeconds = [a, a].into_iter().sum();
        assert_eq!(sum, a.scaled(2.0));
        assert_eq!(sum - a, a);
        assert_eq!(a.total(), 21.0);
        assert_eq!(
            serde_json::to_string(&a).unwrap(),
            r#"{"terms":1.0,"fast":2.0,"readback":3.0,"qp":4.0,"upload":5.0,"other":6.0}"#
        );
    }
}
