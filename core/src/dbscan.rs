//! DBSCAN with the cosine metric, on unit vectors.
//!
//! Written here rather than taken from a crate: `linfa-clustering` and `petal-clustering` bring
//! the `ndarray`/`linfa` stacks and search neighbourhoods with k-d or ball trees, which degrade to
//! worse than brute force at 512 dimensions; the `dbscan` crate calls a Euclidean distance per
//! pair. On unit vectors the cosine distance is `1 - dot`, so all neighbourhoods come from one
//! `n x n` Gram matrix, which [`kernels::gemm_nt`] computes at matrix-multiply speed. The
//! expansion itself is the textbook algorithm, in index order, so labels are deterministic and
//! match scikit-learn's `DBSCAN(metric="cosine")` (cluster numbers in order of their first core
//! point, border points to the first cluster that reaches them).

use crate::kernels;

/// Cluster labels of a DBSCAN run: `Some(cluster)` or `None` for noise. Clusters are numbered
/// `0..n_clusters` in order of discovery.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Labels {
    pub labels: Vec<Option<usize>>,
    pub n_clusters: usize,
}

impl Labels {
    /// The members of each cluster, in index order.
    pub fn clusters(&self) -> Vec<Vec<usize>> {
        let mut out = vec![Vec::new(); self.n_clusters];
        for (i, l) in self.labels.iter().enumerate() {
            if let Some(c) = l {
                out[*c].push(i);
            }
        }
        out
    }
}

/// Run DBSCAN on `points` (row-major, `dim` columns, unit norm). A point is a core point when at
/// least `min_samples` points (itself included) lie within cosine distance `eps`.
pub fn dbscan(points: &[f32], dim: usize, eps: f32, min_samples: usize) -> Labels {
    let n = points.len().checked_div(dim).unwrap_or(0);
    if n == 0 {
        return Labels { labels: Vec::new(), n_clusters: 0 };
    }
    let mut gram = vec![0.0f32; n * n];
    kernels::gemm_nt(points, points, dim, &mut gram);
    // distance <= eps  <=>  dot >= 1 - eps
    let min_sim = 1.0 - eps;
    let neighbours: Vec<Vec<usize>> = gram
        .chunks_exact(n)
        .enumerate()
        .map(|(i, row)| (0..n).filter(|&j| j != i && row[j] >= min_sim).collect())
        .collect();
    dbscan_graph(&neighbours, min_samples)
}

/// DBSCAN on a precomputed neighbourhood graph: `neighbours[i]` lists the points within eps of
/// point i (itself excluded). A point is core when it has at least `min_samples - 1` neighbours.
pub fn dbscan_graph(neighbours: &[Vec<usize>], min_samples: usize) -> Labels {
    dbscan_by(neighbours.len(), min_samples, |i| neighbours[i].len(), |i| neighbours[i].iter().copied())
}

/// [`dbscan_graph`] on a graph given by each point's degree and its neighbours, in any order:
/// a cluster is expanded whole before the next start is looked at, so the points it takes do
/// not depend on the order its members' neighbours are visited in.
pub fn dbscan_by<I: IntoIterator<Item = usize>>(
    n: usize,
    min_samples: usize,
    degree: impl Fn(usize) -> usize,
    neighbours: impl Fn(usize) -> I,
) -> Labels {
    let is_core: Vec<bool> = (0..n).map(|i| degree(i) + 1 >= min_samples).collect();
    let mut labels: Vec<Option<usize>> = vec![None; n];
    let mut n_clusters = 0;
    let mut stack = Vec::new();
    for start in 0..n {
        if labels[start].is_some() || !is_core[start] {
            continue;
        }
        let cluster = n_clusters;
        n_clusters += 1;
        labels[start] = Some(cluster);
        stack.push(start);
        while let Some(p) = stack.pop() {
            // Only core points extend a cluster; border points join it and stop.
            for q in neighbours(p) {
                if labels[q].is_none() {
                    labels[q] = Some(cluster);
                    if is_core[q] {
                        stack.push(q);
                    }
                }
            }
        }
    }
    Labels { labels, n_clusters }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: &[f32]) -> Vec<f32> {
        let mut v = v.to_vec();
        assert!(kernels::normalize(&mut v));
        v
    }

    #[test]
    fn two_groups_and_noise() {
        let mut pts = Vec::new();
        for p in [
            [1.0, 0.0, 0.0],
            [1.0, 0.05, 0.0],
            [1.0, 0.0, 0.05],
            [0.0, 1.0, 0.0],
            [0.05, 1.0, 0.0],
            [0.0, 0.0, 1.0], // alone: noise
        ] {
            pts.extend(unit(&p));
        }
        let l = dbscan(&pts, 3, 0.1, 2);
        assert_eq!(l.n_clusters, 2);
        assert_eq!(l.labels, vec![Some(0), Some(0), Some(0), Some(1), Some(1), None]);
        assert_eq!(l.clusters(), vec![vec![0, 1, 2], vec![3, 4]]);
    }

    #[test]
    fn border_point_joins_but_does_not_extend() {
        // a - b - c on a great circle, each step ~0.08 distance; with min_samples 3 only b is
        // core, so a and c join b's cluster; d, far from c but near it would chain otherwise.
        let ang = |t: f32| unit(&[t.cos(), t.sin(), 0.0]);
        let step = 0.4f32; // 1 - cos(0.4) = 0.079
        let mut pts = Vec::new();
        for k in 0..3 {
            pts.extend(ang(k as f32 * step));
        }
        pts.extend(ang(3.0 * step));
        let l = dbscan(&pts, 3, 0.1, 3);
        // points 1 and 2 are core (each sees itself and two neighbours); 0 and 3 are borders.
        assert_eq!(l.labels, vec![Some(0); 4]);
        let l = dbscan(&pts, 3, 0.1, 4);
        assert_eq!(l.labels, vec![None; 4]);
    }

    #[test]
    fn empty_input() {
        let l = dbscan(&[], 8, 0.1, 2);
        assert_eq!(l.n_clusters, 0);
        assert!(l.labels.is_empty());
    }
}
