//! The reconstruction CNF: exact divergence against finite differences, Hutchinson's
//! estimator against it, and the log-likelihood's change of variables against a numerical
//! Jacobian determinant of the flow map.

use motionkit_caspr::cnf::{CnfConfig, Solver, Trace};
use motionkit_core::backend::{cpu, tensor, to_vec, to_vec_f64, with_seed};

fn config(solver: Solver) -> CnfConfig {
    CnfConfig { hidden: vec![16, 16], context: 5, solver, trace: Trace::Exact, end_time: 0.5 }
}

fn inputs(f: usize, n: usize, seed: u64) -> (Vec<f32>, Vec<f32>) {
    let mut rng = motionkit_base::Rng::new(seed);
    let x = (0..f * n * 3).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    let c = (0..f * 5).map(|_| rng.uniform(-1.0, 1.0) as f32).collect();
    (x, c)
}

#[test]
fn the_exact_divergence_matches_finite_differences() {
    let device = cpu();
    let cnf = with_seed(&device, 2, || config(Solver::Rk4 { steps: 2 }).init(&device));
    let (f, n) = (2, 7);
    let (x, c) = inputs(f, n, 1);
    let code = tensor(c, [f, 5], &device);
    let (_, trace) = cnf.field(0.3, tensor(x.clone(), [f, n, 3], &device), code.clone());
    let trace = to_vec_f64(trace);
    let h = 1e-2f32;
    let mut numeric = vec![0.0f64; f * n];
    for axis in 0..3 {
        let shifted = |sign: f32| {
            let mut y = x.clone();
            for p in 0..f * n {
                y[p * 3 + axis] += sign * h;
            }
            to_vec(cnf.field(0.3, tensor(y, [f, n, 3], &device), code.clone()).0)
        };
        let (plus, minus) = (shifted(1.0), shifted(-1.0));
        for p in 0..f * n {
            numeric[p] += ((plus[p * 3 + axis] - minus[p * 3 + axis]) / (2.0 * h)) as f64;
        }
    }
    for p in 0..f * n {
        assert!(
            (trace[p] - numeric[p]).abs() < 2e-3 * (1.0 + numeric[p].abs()),
            "point {p}: {} vs {}",
            trace[p],
            numeric[p]
        );
    }
}

#[test]
fn hutchinson_averages_to_the_exact_log_likelihood() {
    let device = cpu();
    let cnf = with_seed(&device, 3, || config(Solver::Rk4 { steps: 4 }).init(&device));
    let (f, n) = (1, 5);
    let (x, c) = inputs(f, n, 2);
    let x = tensor(x, [f, n, 3], &device);
    let code = tensor(c, [f, 5], &device);
    let exact = to_vec_f64(cnf.log_likelihood(x.clone(), code.clone(), None).unwrap().log_p);
    let mut rng = motionkit_base::Rng::new(9);
    let draws = 400;
    let mut mean = vec![0.0; n];
    for _ in 0..draws {
        let e: Vec<f32> = (0..n * 3).map(|_| rng.normal() as f32).collect();
        let ll = to_vec_f64(
            cnf.log_likelihood(x.clone(), code.clone(), Some(tensor(e, [f, n, 3], &device)))
                .unwrap()
                .log_p,
        );
        for p in 0..n {
            mean[p] += ll[p] / draws as f64;
        }
    }
    for p in 0..n {
        assert!(
            (mean[p] - exact[p]).abs() < 0.05 * (1.0 + exact[p].abs()),
            "{} vs {}",
            mean[p],
            exact[p]
        );
    }
}

#[test]
fn log_likelihood_is_the_change_of_variables_and_sampling_inverts_the_flow() {
    let device = cpu();
    let solver = Solver::Dopri5 { rtol: 1e-6, atol: 1e-6 };
    let cnf = with_seed(&device, 4, || config(solver).init(&device));
    let (f, n) = (1, 3);
    let (x, c) = inputs(f, n, 3);
    let code = tensor(c, [f, 5], &device);
    let log_p = |x: &[f32]| {
        let y = cnf.log_likelihood(tensor(x.to_vec(), [f, n, 3], &device), code.clone(), None);
        to_vec_f64(y.unwrap().log_p)
    };
    // sampling is the flow map z -> x (from the end time back to 0)
    let flow_map = |z: &[f32]| -> Vec<f64> {
        to_vec_f64(cnf.sample(tensor(z.to_vec(), [f, n, 3], &device), code.clone()).unwrap())
    };
    // sampling maps z to x; the log-likelihood of the sampled x must be log N(z) - log|det ∂x/∂z|
    let z = x.clone();
    let xs = flow_map(&z);
    let h = 1e-3;
    let mut jac = vec![[[0.0f64; 3]; 3]; n];
    for axis in 0..3 {
        let shifted = |sign: f64| {
            let mut y = z.clone();
            for p in 0..n {
                y[p * 3 + axis] += (sign * h) as f32;
            }
            flow_map(&y)
        };
        let (plus, minus) = (shifted(1.0), shifted(-1.0));
        for p in 0..n {
            for out in 0..3 {
                jac[p][out][axis] = (plus[p * 3 + out] - minus[p * 3 + out]) / (2.0 * h);
            }
        }
    }
    let ll = log_p(&xs.iter().map(|&v| v as f32).collect::<Vec<_>>());
    for p in 0..n {
        let j = jac[p];
        let det = j[0][0] * (j[1][1] * j[2][2] - j[1][2] * j[2][1])
            - j[0][1] * (j[1][0] * j[2][2] - j[1][2] * j[2][0])
            + j[0][2] * (j[1][0] * j[2][1] - j[1][1] * j[2][0]);
        let zp: Vec<f64> = (0..3).map(|k| z[p * 3 + k] as f64).collect();
        let log_n =
            -0.5 * zp.iter().map(|v| v * v).sum::<f64>() - 1.5 * (2.0 * std::f64::consts::PI).ln();
        let expected = log_n - det.abs().ln();
        assert!((ll[p] - expected).abs() < 2e-3, "point {p}: {} vs {expected}", ll[p]);
    }
    assert!((motionkit_core::backend::scalar(cnf.end_time()) - 0.5).abs() < 1e-6);
}
