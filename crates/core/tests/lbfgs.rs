//! L-BFGS with the strong Wolfe line search: it solves Rosenbrock and quadratics in few
//! evaluations, far fewer than Adam needs, respects its limits, and stops on non-finite values.

use motionkit_core::optim::{HostAdam, LbfgsConfig, LineSearch, Termination, lbfgs};

/// The n-dimensional Rosenbrock function and its gradient.
fn rosenbrock(x: &[f64]) -> (f64, Vec<f64>) {
    let n = x.len();
    let mut f = 0.0;
    let mut g = vec![0.0; n];
    for i in 0..n - 1 {
        let (a, b) = (1.0 - x[i], x[i + 1] - x[i] * x[i]);
        f += a * a + 100.0 * b * b;
        g[i] += -2.0 * a - 400.0 * x[i] * b;
        g[i + 1] += 200.0 * b;
    }
    (f, g)
}

fn config(max_iters: usize) -> LbfgsConfig {
    LbfgsConfig {
        max_iters,
        max_evals: 10 * max_iters,
        tolerance_grad: 1e-10,
        tolerance_change: 1e-14,
        ..LbfgsConfig::default()
    }
}

#[test]
fn solves_rosenbrock_from_the_classic_start() {
    for n in [2, 10] {
        let mut x: Vec<f64> = (0..n).map(|i| if i % 2 == 0 { -1.2 } else { 1.0 }).collect();
        let r = lbfgs(rosenbrock, &mut x, &config(500));
        assert!(x.iter().all(|v| (v - 1.0).abs() < 1e-5), "n = {n}: {x:?} after {r:?}");
        assert!(r.value < 1e-10 && r.evaluations < 400, "{r:?}");
    }
}

#[test]
fn a_quadratic_converges_in_about_its_dimension_and_far_faster_than_adam() {
    // f = 1/2 x^T A x - b^T x with A diagonal, condition number 100
    let n = 20;
    let a: Vec<f64> = (0..n).map(|i| 1.0 + 99.0 * i as f64 / (n - 1) as f64).collect();
    let b: Vec<f64> = (0..n).map(|i| (i as f64).sin()).collect();
    let quad = |x: &[f64]| {
        let f = x.iter().zip(&a).zip(&b).map(|((x, a), b)| 0.5 * a * x * x - b * x).sum::<f64>();
        (f, x.iter().zip(&a).zip(&b).map(|((x, a), b)| a * x - b).collect::<Vec<_>>())
    };
    let mut x = vec![0.0; n];
    let r = lbfgs(quad, &mut x, &config(100));
    assert!(matches!(r.termination, Termination::Gradient | Termination::Stalled), "{r:?}");
    assert!(r.iterations <= 2 * n, "{r:?}");
    for i in 0..n {
        assert!((x[i] - b[i] / a[i]).abs() < 1e-6, "{i}: {} vs {}", x[i], b[i] / a[i]);
    }
    // Adam with a tuned step needs many more gradient evaluations to reach 1e-4
    let mut y = vec![0.0f32; n];
    let mut adam = HostAdam::new(n, 0.05);
    let mut steps = 0;
    while steps < 5000
        && y.iter().zip(&a).zip(&b).any(|((y, a), b)| (*y as f64 - b / a).abs() > 1e-4)
    {
        let g: Vec<f32> =
            y.iter().zip(&a).zip(&b).map(|((y, a), b)| (a * *y as f64 - b) as f32).collect();
        adam.step(&mut y, &g, &vec![1.0; n]);
        steps += 1;
    }
    assert!(steps > 5 * r.evaluations, "Adam {steps} steps, L-BFGS {} evaluations", r.evaluations);
}

#[test]
fn limits_and_failures_are_reported() {
    let mut x = vec![-1.2, 1.0];
    let r = lbfgs(rosenbrock, &mut x, &LbfgsConfig { max_iters: 3, ..config(3) });
    assert_eq!((r.termination, r.iterations), (Termination::IterationLimit, 3));
    let start = vec![-1.2, 1.0];
    let mut x = start.clone();
    let r = lbfgs(rosenbrock, &mut x, &LbfgsConfig { max_evals: 4, ..config(100) });
    assert_eq!(r.termination, Termination::EvaluationLimit);
    assert!(r.value < rosenbrock(&start).0, "each accepted step lowers the value");
    // a function that is non-finite away from the origin: the search never accepts such a point
    let wall = |x: &[f64]| {
        if x[0] > 0.5 {
            (f64::NAN, vec![f64::NAN])
        } else {
            ((x[0] - 2.0).powi(2), vec![2.0 * (x[0] - 2.0)])
        }
    };
    let mut x = vec![0.0];
    let r = lbfgs(wall, &mut x, &config(50));
    assert!(x[0].is_finite() && x[0] <= 0.5 && r.value.is_finite(), "{x:?} {r:?}");
    // a fixed step works too on a well-scaled problem
    let bowl =
        |x: &[f64]| (x.iter().map(|v| v * v).sum::<f64>(), x.iter().map(|v| 2.0 * v).collect());
    let mut x = vec![3.0, -4.0];
    let r =
        lbfgs(bowl, &mut x, &LbfgsConfig { line_search: LineSearch::Fixed, lr: 0.5, ..config(50) });
    assert!(x.iter().all(|v| v.abs() < 1e-6), "{x:?} {r:?}");
}
