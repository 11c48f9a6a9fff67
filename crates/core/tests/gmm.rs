//! The Gaussian mixture: EM recovers a known mixture, never lowers the likelihood, matches the
//! closed form for one component, samples from what it fitted, and its tensor density equals
//! the host one (with the right gradient).

use motionkit_core::backend::{cpu, tensor_f64, to_vec_f64};
use motionkit_core::gmm::{Gmm, GmmConfig};
use motionkit_core::rng::Rng;

/// `n` points from two well separated, correlated 2-D Gaussians with weights 0.3 / 0.7.
fn two_blobs(n: usize, seed: u64) -> Vec<Vec<f64>> {
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|_| {
            let (z0, z1) = (rng.normal(), rng.normal());
            if rng.uniform(0.0, 1.0) < 0.3 {
                // covariance [[1, 0.8], [0.8, 1]]
                vec![-5.0 + z0, 2.0 + 0.8 * z0 + 0.6 * z1]
            } else {
                vec![4.0 + 0.5 * z0, -1.0 + 2.0 * z1]
            }
        })
        .collect()
}

fn config(components: usize) -> GmmConfig {
    GmmConfig { components, seed: 3, ..GmmConfig::default() }
}

#[test]
fn em_recovers_a_known_mixture_and_never_lowers_the_likelihood() {
    let points = two_blobs(4000, 1);
    let gmm = Gmm::fit(&points, &config(2)).unwrap();
    let mut comps = gmm.components.clone();
    comps.sort_by(|a, b| a.mean[0].total_cmp(&b.mean[0]));
    let (a, b) = (&comps[0], &comps[1]);
    assert!(
        (a.weight - 0.3).abs() < 0.03 && (b.weight - 0.7).abs() < 0.03,
        "{} {}",
        a.weight,
        b.weight
    );
    assert!((a.mean[0] + 5.0).abs() < 0.1 && (a.mean[1] - 2.0).abs() < 0.1, "{:?}", a.mean);
    assert!((b.mean[0] - 4.0).abs() < 0.1 && (b.mean[1] + 1.0).abs() < 0.1, "{:?}", b.mean);
    let near = |x: f64, y: f64| (x - y).abs() < 0.1;
    assert!(
        near(a.covariance[0], 1.0) && near(a.covariance[1], 0.8) && near(a.covariance[3], 1.0),
        "{:?}",
        a.covariance
    );
    assert!(
        near(b.covariance[0], 0.25)
            && near(b.covariance[1], 0.0)
            && (b.covariance[3] - 4.0).abs() < 0.3,
        "{:?}",
        b.covariance
    );
    for w in gmm.history.windows(2) {
        assert!(w[1] >= w[0] - 1e-9, "EM lowered the likelihood: {:?}", gmm.history);
    }
    // the same seed fits the same mixture
    assert_eq!(Gmm::fit(&points, &config(2)).unwrap(), gmm);
}

#[test]
fn one_component_is_the_gaussian_of_the_data() {
    let points = two_blobs(500, 2);
    let gmm = Gmm::fit(&points, &GmmConfig { reg_covar: 0.0, ..config(1) }).unwrap();
    let n = points.len() as f64;
    let mean: Vec<f64> = (0..2).map(|i| points.iter().map(|p| p[i]).sum::<f64>() / n).collect();
    let cov: Vec<f64> = (0..4)
        .map(|k| {
            points.iter().map(|p| (p[k / 2] - mean[k / 2]) * (p[k % 2] - mean[k % 2])).sum::<f64>()
                / n
        })
        .collect();
    let c = &gmm.components[0];
    assert!((c.weight - 1.0).abs() < 1e-12);
    for i in 0..2 {
        assert!((c.mean[i] - mean[i]).abs() < 1e-9);
    }
    for k in 0..4 {
        assert!((c.covariance[k] - cov[k]).abs() < 1e-9);
    }
    // closed-form log density
    let x = [0.3, -0.7];
    let det = cov[0] * cov[3] - cov[1] * cov[2];
    let (dx, dy) = (x[0] - mean[0], x[1] - mean[1]);
    let maha = (cov[3] * dx * dx - 2.0 * cov[1] * dx * dy + cov[0] * dy * dy) / det;
    let expected = -0.5 * (maha + det.ln() + 2.0 * (2.0 * std::f64::consts::PI).ln());
    assert!((gmm.log_prob(&x) - expected).abs() < 1e-9, "{} vs {expected}", gmm.log_prob(&x));
}

#[test]
fn samples_follow_the_fitted_mixture() {
    let gmm = Gmm::fit(&two_blobs(3000, 4), &config(2)).unwrap();
    let mut rng = Rng::new(9);
    let samples: Vec<Vec<f64>> = (0..4000).map(|_| gmm.sample(&mut rng)).collect();
    let left = samples.iter().filter(|s| s[0] < 0.0).count() as f64 / samples.len() as f64;
    assert!((left - 0.3).abs() < 0.03, "{left}");
    // refitting the samples gives back the mixture's mean log-likelihood on fresh data
    let refit = Gmm::fit(&samples, &config(2)).unwrap();
    let test = two_blobs(2000, 5);
    let ll = |g: &Gmm| test.iter().map(|p| g.log_prob(p)).sum::<f64>() / test.len() as f64;
    assert!((ll(&gmm) - ll(&refit)).abs() < 0.05, "{} vs {}", ll(&gmm), ll(&refit));
}

#[test]
fn tensor_density_equals_the_host_one_and_has_its_gradient() {
    let gmm = Gmm::fit(&two_blobs(1000, 6), &config(3)).unwrap();
    let dev = cpu().autodiff();
    let xs = [[0.5, 1.0], [-4.0, 2.5], [3.0, -3.0], [10.0, 10.0]];
    let x = tensor_f64(xs.iter().flatten().copied().collect(), [4, 2], &dev).require_grad();
    let lp = gmm.log_prob_tensor(x.clone());
    let values = to_vec_f64(lp.clone());
    for (v, p) in values.iter().zip(&xs) {
        assert!((v - gmm.log_prob(p)).abs() < 1e-3 * (1.0 + v.abs()), "{v} vs {}", gmm.log_prob(p));
    }
    let grad = to_vec_f64(x.grad(&lp.sum().backward()).unwrap());
    let h = 1e-4;
    for (i, p) in xs.iter().enumerate() {
        for j in 0..2 {
            let (mut up, mut down) = (*p, *p);
            up[j] += h;
            down[j] -= h;
            let fd = (gmm.log_prob(&up) - gmm.log_prob(&down)) / (2.0 * h);
            assert!(
                (grad[i * 2 + j] - fd).abs() < 1e-2 * (1.0 + fd.abs()),
                "point {i} dim {j}: {} vs {fd}",
                grad[i * 2 + j]
            );
        }
    }
}

#[test]
fn bad_input_is_named() {
    let e = Gmm::fit(&[vec![0.0, 1.0]], &config(2)).unwrap_err().to_string();
    assert!(e.contains("1 points cannot fit 2 components"), "{e}");
    let e = Gmm::fit(&[vec![0.0, 1.0], vec![f64::NAN, 0.0], vec![1.0, 1.0]], &config(2))
        .unwrap_err()
        .to_string();
    assert!(e.contains("point 1"), "{e}");
}
