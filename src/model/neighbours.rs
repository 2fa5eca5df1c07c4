//! Which agents are within range of each other, found with a uniform cell grid in O(N)
//! expected time (docs/maths.md §3, "Neighbours"), and the per-agent lists of partners that the
//! neighbour-sparse model runs on.
//!
//! Every pair term of the model (h_ij, a_ij, W_ij and their rows) vanishes from d_c on, so the
//! pairs closer than d_c are all the model needs. A grid of square cells of side d_c puts the
//! partners of an agent in its own cell or one of the eight around it: each agent compares
//! itself with the agents of nine cells, a number bounded by the density of the swarm, not by N.

use glam::DVec2;
use std::collections::HashMap;

/// The pairs (i, j), i < j, with ‖x_i − x_j‖ < `range`, in increasing (i, j).
///
/// The cell of x is ⌊x / range⌋ in each axis; a pair closer than `range` lies in the same or
/// adjacent cells. Positions that are not finite are in no pair (their distances are NaN), and
/// cells of huge coordinates saturate, which only makes a cell hold more agents.
pub fn pairs_within(positions: &[DVec2], range: f64) -> Vec<(usize, usize)> {
    if range.is_nan() || range <= 0.0 {
        return Vec::new();
    }
    let cell = |x: DVec2| ((x.x / range).floor() as i64, (x.y / range).floor() as i64);
    let mut grid: HashMap<(i64, i64), Vec<usize>> = HashMap::with_capacity(positions.len());
    for (i, x) in positions.iter().enumerate() {
        grid.entry(cell(*x)).or_default().push(i);
    }
    let mut pairs = Vec::new();
    let mut mine = Vec::new();
    for (i, x) in positions.iter().enumerate() {
        let (cx, cy) = cell(*x);
        mine.clear();
        for dx in -1..=1 {
            for dy in -1..=1 {
                let key = (cx.saturating_add(dx), cy.saturating_add(dy));
                let Some(agents) = grid.get(&key) else {
                    continue;
                };
                mine.extend(
                    agents
                        .iter()
                        .copied()
                        .filter(|&j| j > i && x.distance(positions[j]) < range),
                );
            }
        }
        mine.sort_unstable();
        // Saturated cells can repeat a key: keep each partner once.
        mine.dedup();
        pairs.extend(mine.iter().map(|&j| (i, j)));
    }
    pairs
}

/// Every agent's partners in increasing order, from a list of pairs (i < j) in increasing
/// (i, j): agent i's slots are `start[i]..start[i + 1]`, slot s names the partner `partner[s]`,
/// the pair `pair[s]` and the slot of the same pair seen from the partner, `mirror[s]`.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Partners {
    /// Slot ranges, N + 1 entries.
    pub start: Vec<usize>,
    /// The partner of each slot.
    pub partner: Vec<usize>,
    /// The index of each slot's pair in the list it was built from.
    pub pair: Vec<usize>,
    /// The partner's slot of the same pair.
    pub mirror: Vec<usize>,
}

impl Partners {
    /// The partner lists of `n` agents from `pairs` (i < j, increasing).
    pub fn new(n: usize, pairs: impl ExactSizeIterator<Item = (usize, usize)> + Clone) -> Self {
        let mut start = vec![0; n + 1];
        for (i, j) in pairs.clone() {
            start[i + 1] += 1;
            start[j + 1] += 1;
        }
        for i in 0..n {
            start[i + 1] += start[i];
        }
        let slots = start[n];
        let mut next = start.clone();
        let (mut partner, mut pair, mut mirror) = (vec![0; slots], vec![0; slots], vec![0; slots]);
        // In increasing (i, j), agent i first meets its partners below it (as the j of (a, i),
        // a increasing) and then those above (as the i of (i, b), b increasing): its slots fill
        // in increasing partner order.
        for (p, (i, j)) in pairs.enumerate() {
            let (si, sj) = (next[i], next[j]);
            next[i] += 1;
            next[j] += 1;
            partner[si] = j;
            partner[sj] = i;
            pair[si] = p;
            pair[sj] = p;
            mirror[si] = sj;
            mirror[sj] = si;
        }
        Partners {
            start,
            partner,
            pair,
            mirror,
        }
    }

    /// Agent i's slots.
    pub fn slots(&self, i: usize) -> std::ops::Range<usize> {
        self.start[i]..self.start[i + 1]
    }

    /// Agent i's number of partners.
    pub fn degree(&self, i: usize) -> usize {
        self.start[i + 1] - self.start[i]
    }

    /// Number of slots (twice the number of pairs).
    pub fn len(&self) -> usize {
        self.partner.len()
    }

    /// Whether there are no pairs.
    pub fn is_empty(&self) -> bool {
        self.partner.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};

    fn brute(x: &[DVec2], range: f64) -> Vec<(usize, usize)> {
        let mut out = Vec::new();
        for i in 0..x.len() {
            for j in i + 1..x.len() {
                if x[i].distance(x[j]) < range {
                    out.push((i, j));
                }
            }
        }
        out
    }

    /// The grid finds exactly the pairs of the all-pairs search, on random clouds of several
    /// densities, negative coordinates and points on cell boundaries included.
    #[test]
    fn grid_pairs_equal_all_pairs() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for (n, side) in [(0, 1.0), (1, 1.0), (50, 1.0), (300, 10.0), (400, 40.0)] {
            let mut x: Vec<DVec2> = (0..n)
                .map(|_| DVec2::new(rng.random_range(-side..side), rng.random_range(-side..side)))
                .collect();
            // Points exactly on cell edges and a pair exactly `range` apart (not a pair).
            x.extend([
                DVec2::new(0.9, 0.0),
                DVec2::new(1.8, 0.0),
                DVec2::new(-0.9, 0.9),
            ]);
            assert_eq!(pairs_within(&x, 0.9), brute(&x, 0.9), "n = {n}");
        }
        let bad = [
            DVec2::new(f64::NAN, 0.0),
            DVec2::ZERO,
            DVec2::new(1e300, 0.0),
        ];
        assert_eq!(pairs_within(&bad, 0.9), Vec::<(usize, usize)>::new());
    }

    #[test]
    fn partner_slots_are_sorted_and_mirrored() {
        let pairs = [(0, 2), (0, 3), (1, 2), (2, 3)];
        let p = Partners::new(4, pairs.iter().copied());
        assert_eq!(p.start, vec![0, 2, 3, 6, 8]);
        assert_eq!(p.partner, vec![2, 3, 2, 0, 1, 3, 0, 2]);
        for s in 0..p.len() {
            let m = p.mirror[s];
            assert_eq!(p.mirror[m], s);
            assert_eq!(p.pair[m], p.pair[s]);
        }
        for i in 0..4 {
            let ps: Vec<usize> = p.slots(i).map(|s| p.partner[s]).collect();
            assert!(ps.windows(2).all(|w| w[0] < w[1]), "agent {i}: {ps:?}");
        }
    }
}
