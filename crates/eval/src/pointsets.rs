//! Distances between 3D point sets (thesis eqs. 3.3 and 3.4): Chamfer distance, and the earth
//! mover's distance exactly (Hungarian algorithm, for small sets) or approximately (Bertsekas'
//! auction with epsilon scaling, as the reference's approximation [15]).
//!
//! Both use squared Euclidean distances and average over points; the thesis reports them x 1000.

/// A 3D point.
pub type P3 = [f32; 3];

fn d2(a: P3, b: P3) -> f64 {
    let d = [(a[0] - b[0]) as f64, (a[1] - b[1]) as f64, (a[2] - b[2]) as f64];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

fn mean_nearest(from: &[P3], to: &[P3]) -> f64 {
    from.iter().map(|&p| to.iter().map(|&q| d2(p, q)).fold(f64::INFINITY, f64::min)).sum::<f64>()
        / from.len().max(1) as f64
}

/// Eq. 3.3: mean squared distance to the nearest point of the other set, both ways, summed.
/// Empty sets give infinity.
pub fn chamfer(a: &[P3], b: &[P3]) -> f64 {
    if a.is_empty() || b.is_empty() {
        return f64::INFINITY;
    }
    mean_nearest(a, b) + mean_nearest(b, a)
}

/// Eq. 3.4 exactly: the mean squared distance of the best bijection between equal-size sets
/// (O(n^3) shortest augmenting paths; use for a few hundred points at most).
pub fn emd_exact(a: &[P3], b: &[P3]) -> f64 {
    assert_eq!(a.len(), b.len(), "emd: the sets must have the same size");
    let n = a.len();
    if n == 0 {
        return 0.0;
    }
    // Hungarian algorithm (potentials u, v; 1-based with a virtual column 0)
    let cost = |i: usize, j: usize| d2(a[i - 1], b[j - 1]);
    let (mut u, mut v) = (vec![0.0; n + 1], vec![0.0; n + 1]);
    let mut matched = vec![0usize; n + 1]; // matched[j] = row assigned to column j
    let mut way = vec![0usize; n + 1];
    for i in 1..=n {
        matched[0] = i;
        let mut j0 = 0;
        let mut min_to = vec![f64::INFINITY; n + 1];
        let mut used = vec![false; n + 1];
        loop {
            used[j0] = true;
            let i0 = matched[j0];
            let (mut delta, mut j1) = (f64::INFINITY, 0);
            for j in 1..=n {
                if !used[j] {
                    let c = cost(i0, j) - u[i0] - v[j];
                    if c < min_to[j] {
                        min_to[j] = c;
                        way[j] = j0;
                    }
                    if min_to[j] < delta {
                        delta = min_to[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[matched[j]] += delta;
                    v[j] -= delta;
                } else {
                    min_to[j] -= delta;
                }
            }
            j0 = j1;
            if matched[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            matched[j0] = matched[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    (1..=n).map(|j| cost(matched[j], j)).sum::<f64>() / n as f64
}

/// Eq. 3.4 approximately: an auction (Bertsekas) with epsilon scaling down to `epsilon` (in
/// squared-distance units); the assignment found costs at most `epsilon` per point more than
/// the optimum. Sets must have the same size.
pub fn emd_auction(a: &[P3], b: &[P3], epsilon: f64) -> f64 {
    assert_eq!(a.len(), b.len(), "emd: the sets must have the same size");
    let n = a.len();
    if n == 0 {
        return 0.0;
    }
    let cost: Vec<f64> = (0..n * n).map(|k| d2(a[k / n], b[k % n])).collect();
    let max_cost = cost.iter().copied().fold(0.0, f64::max);
    let mut price = vec![0.0f64; n];
    let mut owner = vec![usize::MAX; n]; // owner[j] = bidder holding object j
    let mut assigned = vec![usize::MAX; n]; // assigned[i] = object held by bidder i
    let mut eps = (max_cost / 4.0).max(epsilon);
    loop {
        owner.iter_mut().for_each(|o| *o = usize::MAX);
        assigned.iter_mut().for_each(|o| *o = usize::MAX);
        let mut free: Vec<usize> = (0..n).rev().collect();
        while let Some(i) = free.pop() {
            // value of object j to bidder i: -cost - price
            let row = &cost[i * n..(i + 1) * n];
            let (mut best, mut best_value, mut second_value) =
                (0, f64::NEG_INFINITY, f64::NEG_INFINITY);
            for j in 0..n {
                let value = -row[j] - price[j];
                if value > best_value {
                    second_value = best_value;
                    best_value = value;
                    best = j;
                } else if value > second_value {
                    second_value = value;
                }
            }
            if !second_value.is_finite() {
                second_value = best_value;
            }
            price[best] += best_value - second_value + eps;
            if owner[best] != usize::MAX {
                let previous = owner[best];
                assigned[previous] = usize::MAX;
                free.push(previous);
            }
            owner[best] = i;
            assigned[i] = best;
        }
        if eps <= epsilon {
            break;
        }
        eps = (eps / 5.0).max(epsilon);
    }
    (0..n).map(|i| cost[i * n + assigned[i]]).sum::<f64>() / n as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64) -> Vec<P3> {
        // a small deterministic generator (eval depends on nothing but std)
        let mut s = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            ((s >> 33) as f64 / (1u64 << 31) as f64) as f32
        };
        (0..n).map(|_| [next(), next(), next()]).collect()
    }

    fn permutations(n: usize) -> Vec<Vec<usize>> {
        if n == 0 {
            return vec![vec![]];
        }
        let mut out = Vec::new();
        for p in permutations(n - 1) {
            for k in 0..=p.len() {
                let mut q = p.clone();
                q.insert(k, n - 1);
                out.push(q);
            }
        }
        out
    }

    #[test]
    fn exact_emd_is_the_best_bijection_found_by_brute_force() {
        for seed in 0..5 {
            let (a, b) = (cloud(6, seed), cloud(6, seed + 100));
            let brute = permutations(6)
                .iter()
                .map(|p| (0..6).map(|i| d2(a[i], b[p[i]])).sum::<f64>() / 6.0)
                .fold(f64::INFINITY, f64::min);
            assert!((emd_exact(&a, &b) - brute).abs() < 1e-12, "seed {seed}");
        }
        let a = cloud(9, 3);
        assert!(emd_exact(&a, &a).abs() < 1e-15);
    }

    #[test]
    fn the_auction_is_within_its_epsilon_of_the_exact_emd() {
        let (a, b) = (cloud(120, 1), cloud(120, 2));
        let exact = emd_exact(&a, &b);
        let approx = emd_auction(&a, &b, 1e-4);
        assert!(approx >= exact - 1e-12 && approx <= exact + 1e-4, "{approx} vs {exact}");
    }

    #[test]
    fn chamfer_is_the_two_way_mean_squared_nearest_distance() {
        let a = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]];
        let b = vec![[0.0, 0.0, 0.5]];
        // a -> b: 0.25 and 1.25, mean 0.75; b -> a: 0.25
        assert!((chamfer(&a, &b) - 1.0).abs() < 1e-12);
        assert_eq!(chamfer(&a, &a), 0.0);
        assert!(chamfer(&a, &[]).is_infinite());
    }
}
