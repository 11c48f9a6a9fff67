//! Host-side point set operations of PointNet++ (index structures; no gradients flow through
//! them): farthest point sampling, ball query and three nearest neighbours with inverse
//! distance weights. Frames are independent; each works on `[N, 3]` `f32` coordinates.

/// Farthest point sampling: `count` indices (at most `points.len()`), starting at point 0, each
/// next the point farthest from those chosen (ties to the lowest index), as the reference CUDA
/// kernel.
pub fn farthest_point_sample(points: &[[f32; 3]], count: usize) -> Vec<usize> {
    let n = points.len();
    let count = count.min(n);
    let mut chosen = Vec::with_capacity(count);
    if count == 0 {
        return chosen;
    }
    let mut nearest = vec![f32::INFINITY; n];
    let mut last = 0usize;
    chosen.push(0);
    for _ in 1..count {
        let p = points[last];
        let mut best = (0usize, -1.0f32);
        for (i, q) in points.iter().enumerate() {
            let d = dist2(p, *q);
            if d < nearest[i] {
                nearest[i] = d;
            }
            if nearest[i] > best.1 {
                best = (i, nearest[i]);
            }
        }
        last = best.0;
        chosen.push(last);
    }
    chosen
}

fn dist2(a: [f32; 3], b: [f32; 3]) -> f32 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Ball query: for each centre, the first `samples` points (in index order) within `radius`,
/// padded by repeating the first one found; a centre with no point in reach (not possible
/// when centres are points of the set) gets the nearest point.
pub fn ball_query(
    points: &[[f32; 3]],
    centres: &[[f32; 3]],
    radius: f32,
    samples: usize,
) -> Vec<usize> {
    let r2 = radius * radius;
    let mut out = Vec::with_capacity(centres.len() * samples);
    for &c in centres {
        let start = out.len();
        for (i, &p) in points.iter().enumerate() {
            if dist2(c, p) <= r2 {
                out.push(i);
                if out.len() - start == samples {
                    break;
                }
            }
        }
        let found = out.len() - start;
        let fill = if found == 0 {
            (0..points.len())
                .min_by(|&a, &b| dist2(c, points[a]).total_cmp(&dist2(c, points[b])))
                .unwrap_or(0)
        } else {
            out[start]
        };
        out.resize(start + samples, fill);
    }
    out
}

/// For each query point, its three nearest `known` points and normalized inverse-distance
/// weights `1 / (d + 1e-8)` (PointNet++ feature propagation). Fewer than three known points
/// repeat the last.
pub fn three_nearest(queries: &[[f32; 3]], known: &[[f32; 3]]) -> (Vec<usize>, Vec<f32>) {
    let mut index = Vec::with_capacity(queries.len() * 3);
    let mut weight = Vec::with_capacity(queries.len() * 3);
    for &q in queries {
        let mut best = [(f32::INFINITY, 0usize); 3];
        for (i, &k) in known.iter().enumerate() {
            let d = dist2(q, k);
            if d < best[2].0 {
                best[2] = (d, i);
                if best[2].0 < best[1].0 {
                    best.swap(1, 2);
                    if best[1].0 < best[0].0 {
                        best.swap(0, 1);
                    }
                }
            }
        }
        for j in 1..3 {
            if !best[j].0.is_finite() {
                best[j] = best[j - 1];
            }
        }
        let inv: Vec<f32> = best.iter().map(|b| 1.0 / (b.0.sqrt() + 1e-8)).collect();
        let total: f32 = inv.iter().sum();
        for j in 0..3 {
            index.push(best[j].1);
            weight.push(inv[j] / total);
        }
    }
    (index, weight)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut rng = motionkit_base::Rng::new(seed);
        (0..n).map(|_| [0; 3].map(|_| rng.uniform(-1.0, 1.0) as f32)).collect()
    }

    #[test]
    fn fps_picks_the_farthest_point_each_time() {
        let p = cloud(300, 1);
        let chosen = farthest_point_sample(&p, 40);
        assert_eq!(chosen[0], 0);
        let mut unique = chosen.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), 40);
        // brute force: each pick maximizes the distance to the earlier picks
        for k in 1..chosen.len() {
            let d = |i: usize| {
                chosen[..k].iter().map(|&c| dist2(p[i], p[c])).fold(f32::INFINITY, f32::min)
            };
            let best = (0..p.len()).map(d).fold(0.0, f32::max);
            assert_eq!(d(chosen[k]), best);
        }
        assert_eq!(farthest_point_sample(&p[..5], 9).len(), 5);
    }

    #[test]
    fn ball_query_takes_the_first_points_in_reach_and_pads_with_the_first() {
        let p = cloud(500, 2);
        let centres = vec![p[7], [5.0, 5.0, 5.0]];
        let idx = ball_query(&p, &centres, 0.3, 16);
        assert_eq!(idx.len(), 32);
        let expected: Vec<usize> =
            (0..p.len()).filter(|&i| dist2(p[i], p[7]) <= 0.09).take(16).collect();
        assert_eq!(&idx[..expected.len()], &expected[..]);
        assert!(idx[expected.len()..16].iter().all(|&i| i == expected[0]));
        // far away: the nearest point, repeated
        let nearest = (0..p.len())
            .min_by(|&a, &b| dist2(p[a], [5.0; 3]).total_cmp(&dist2(p[b], [5.0; 3])))
            .unwrap();
        assert!(idx[16..].iter().all(|&i| i == nearest));
    }

    #[test]
    fn three_nearest_weights_sum_to_one_and_favour_the_nearest() {
        let known = cloud(50, 3);
        let queries = cloud(20, 4);
        let (idx, w) = three_nearest(&queries, &known);
        for (q, query) in queries.iter().enumerate() {
            let mut order: Vec<usize> = (0..known.len()).collect();
            order.sort_by(|&a, &b| dist2(*query, known[a]).total_cmp(&dist2(*query, known[b])));
            assert_eq!(&idx[q * 3..q * 3 + 3], &order[..3]);
            assert!((w[q * 3..q * 3 + 3].iter().sum::<f32>() - 1.0).abs() < 1e-5);
            assert!(w[q * 3] >= w[q * 3 + 1] && w[q * 3 + 1] >= w[q * 3 + 2]);
        }
    }
}
