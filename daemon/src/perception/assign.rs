//! Minimum-cost assignment of rows to columns (the Hungarian method, Kuhn-Munkres with
//! potentials, O(n^2 m)), for the tracker's association step.
//!
//! Written here rather than taken from a crate: the maintained solvers either take integer
//! weights only (`pathfinding`'s `kuhn_munkres`) or bring `ndarray` along (`lapjv`), and the
//! matrices are tracks x detections of one frame (tens).

/// The pairs `(row, column)` of a minimum-cost assignment of `cost` (`rows x cols`, row-major)
/// whose cost is at most `max_cost`; rows and columns left over stay unassigned. Pairs above
/// `max_cost` are never made, so a cheap pair is never given up to make room for one that is
/// refused anyway.
pub fn assign(cost: &[f64], rows: usize, cols: usize, max_cost: f64) -> Vec<(usize, usize)> {
    if rows == 0 || cols == 0 {
        return Vec::new();
    }
    debug_assert_eq!(cost.len(), rows * cols);
    // A pair above the gate costs as much as leaving both sides unassigned: pad to a square of
    // n = rows + cols where every row may instead take a dummy column (and every column a dummy
    // row) at the gate's cost.
    let n = rows + cols;
    let gate = max_cost.max(0.0) + 1e-9;
    let c = |i: usize, j: usize| -> f64 {
        match (i < rows, j < cols) {
            (true, true) => {
                let v = cost[i * cols + j];
                if v.is_finite() && v <= max_cost { v } else { 2.0 * gate + 1.0 }
            }
            (true, false) | (false, true) => gate,
            (false, false) => 0.0,
        }
    };
    let col_of = hungarian(n, c);
    (0..rows)
        .filter_map(|i| {
            let j = col_of[i];
            (j < cols && cost[i * cols + j].is_finite() && cost[i * cols + j] <= max_cost).then_some((i, j))
        })
        .collect()
}

/// The column of each row in a minimum-cost perfect assignment of the square matrix `c`.
fn hungarian(n: usize, c: impl Fn(usize, usize) -> f64) -> Vec<usize> {
    // 1-based potentials u (rows), v (columns); p[j] is the row matched to column j (0: none).
    let (mut u, mut v) = (vec![0.0f64; n + 1], vec![0.0f64; n + 1]);
    let (mut p, mut way) = (vec![0usize; n + 1], vec![0usize; n + 1]);
    for i in 1..=n {
        p[0] = i;
        let mut j0 = 0;
        let mut minv = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = p[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=n {
                if used[j] {
                    continue;
                }
                let cur = c(i0 - 1, j - 1) - u[i0] - v[j];
                if cur < minv[j] {
                    minv[j] = cur;
                    way[j] = j0;
                }
                if minv[j] < delta {
                    delta = minv[j];
                    j1 = j;
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[p[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if p[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            p[j0] = p[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut col_of = vec![0; n];
    for j in 1..=n {
        if p[j] > 0 {
            col_of[p[j] - 1] = j - 1;
        }
    }
    col_of
}

#[cfg(test)]
mod tests {
    use super::*;
    use swarm_reid_core::synth::SplitMix64;

    /// The best total over all partial assignments within the gate, by brute force.
    fn brute(cost: &[f64], rows: usize, cols: usize, max_cost: f64) -> (usize, f64) {
        fn go(i: usize, used: &mut Vec<bool>, c: &[f64], rows: usize, cols: usize, max: f64) -> (usize, f64) {
            if i == rows {
                return (0, 0.0);
            }
            // Unassigned row i.
            let mut best = go(i + 1, used, c, rows, cols, max);
            for j in 0..cols {
                if !used[j] && c[i * cols + j] <= max {
                    used[j] = true;
                    let (n, t) = go(i + 1, used, c, rows, cols, max);
                    used[j] = false;
                    let cand = (n + 1, t + c[i * cols + j]);
                    // More pairs first (each pair saves the gate's cost twice), then less cost.
                    if better(cand, best, max) {
                        best = cand;
                    }
                }
            }
            best
        }
        go(0, &mut vec![false; cols], cost, rows, cols, max_cost)
    }

    /// The padded problem's objective: each unassigned row and column costs the gate.
    fn better(a: (usize, f64), b: (usize, f64), gate: f64) -> bool {
        let obj = |(n, t): (usize, f64)| t - 2.0 * gate * n as f64;
        obj(a) < obj(b) - 1e-9
    }

    #[test]
    fn assignments_are_optimal_against_brute_force_and_respect_the_gate() {
        let mut rng = SplitMix64::new(5);
        for case in 0..300 {
            let rows = (rng.next_u64() % 5) as usize;
            let cols = (rng.next_u64() % 5) as usize;
            let cost: Vec<f64> = (0..rows * cols).map(|_| rng.next_f64()).collect();
            let max_cost = [0.3, 0.7, 1.0][case % 3];
            let got = assign(&cost, rows, cols, max_cost);
            // A matching within the gate...
            let mut seen_r = vec![false; rows];
            let mut seen_c = vec![false; cols];
            for &(i, j) in &got {
                assert!(!seen_r[i] && !seen_c[j] && cost[i * cols + j] <= max_cost, "case {case}: {got:?}");
                seen_r[i] = true;
                seen_c[j] = true;
            }
            // ...as good as the best one.
            let total: f64 = got.iter().map(|&(i, j)| cost[i * cols + j]).sum();
            let want = brute(&cost, rows, cols, max_cost);
            assert!(!better(want, (got.len(), total), max_cost + 1e-9), "case {case}: {got:?} vs {want:?}");
        }
    }

    #[test]
    fn the_cheapest_pairing_wins_over_the_greedy_one() {
        // Greedy would take (0, 0) at 0.1 and leave row 1 with 0.9; the optimum is 0.2 + 0.2.
        let cost = [0.1, 0.2, 0.2, 0.9];
        assert_eq!(assign(&cost, 2, 2, 1.0), [(0, 1), (1, 0)]);
        // Nothing within the gate: nothing assigned; non-finite costs are never taken.
        assert!(assign(&[0.9, f64::NAN], 1, 2, 0.5).is_empty());
        assert!(assign(&[], 0, 3, 1.0).is_empty());
    }
}
