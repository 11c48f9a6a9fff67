//! ODE solvers against known solutions: exponential decay (with the RK4 order of convergence),
//! a harmonic oscillator over a full period, a time-dependent field, backwards integration,
//! gradients through the steps, and the step limit.

use motionkit_core::backend::{cpu, scalar, tensor, to_vec};
use motionkit_core::ode::{AdaptiveConfig, dopri5, dopri5_path, rk4};
use motionkit_core::{Error, Tensor};

fn decay(_t: f64, y: Tensor<2>) -> Tensor<2> {
    -y
}

fn oscillator(_t: f64, y: Tensor<2>) -> Tensor<2> {
    // [x, v]' = [v, -x]
    let x = y.clone().narrow(1, 0, 1);
    let v = y.narrow(1, 1, 1);
    Tensor::cat(vec![v, -x], 1)
}

#[test]
fn rk4_has_fourth_order_accuracy_on_exponential_decay() {
    let dev = cpu();
    let y0 = || tensor(vec![1.0, 2.0], [1, 2], &dev);
    let exact = (-1.0f64).exp();
    let err = |steps| {
        let y = to_vec(rk4(decay, y0(), 0.0, 1.0, steps));
        ((y[0] as f64 - exact).abs()).max((y[1] as f64 - 2.0 * exact).abs() / 2.0)
    };
    let (e10, e20) = (err(10), err(20));
    assert!(e10 < 5e-6, "{e10}");
    // halving the step divides the error by about 2^4 (float32 limits the finest)
    assert!(e10 / e20.max(1e-9) > 10.0, "{e10} / {e20}");
}

#[test]
fn dopri5_meets_its_tolerance_and_adapts_its_steps() {
    let dev = cpu();
    let cfg = AdaptiveConfig { rtol: 1e-6, atol: 1e-6, ..AdaptiveConfig::default() };
    let (y, stats) =
        dopri5(oscillator, tensor(vec![1.0, 0.0], [1, 2], &dev), 0.0, std::f64::consts::TAU, &cfg)
            .unwrap();
    let y = to_vec(y);
    assert!((y[0] - 1.0).abs() < 1e-4 && y[1].abs() < 1e-4, "{y:?}");
    assert_eq!(stats.evaluations, 1 + 6 * (stats.accepted + stats.rejected), "{stats:?}");
    // looser tolerances take fewer steps
    let loose = AdaptiveConfig { rtol: 1e-3, atol: 1e-3, ..cfg.clone() };
    let (_, fewer) = dopri5(
        oscillator,
        tensor(vec![1.0, 0.0], [1, 2], &dev),
        0.0,
        std::f64::consts::TAU,
        &loose,
    )
    .unwrap();
    assert!(fewer.accepted < stats.accepted, "{fewer:?} vs {stats:?}");
    // a time-dependent field, integrated forwards and back
    let ramp = |t: f64, y: Tensor<2>| y.zeros_like() + t;
    let (y, _) = dopri5(ramp, tensor(vec![0.0], [1, 1], &dev), 0.0, 2.0, &cfg).unwrap();
    assert!((scalar(y.clone()) - 2.0).abs() < 1e-5);
    let (back, _) = dopri5(ramp, y, 2.0, 0.0, &cfg).unwrap();
    assert!(scalar(back).abs() < 1e-5);
    // states along a time grid
    let (path, _) =
        dopri5_path(decay, tensor(vec![1.0], [1, 1], &dev), &[0.0, 0.5, 1.0, 2.0], &cfg).unwrap();
    for (y, t) in path.iter().zip([0.0f64, 0.5, 1.0, 2.0]) {
        assert!((scalar(y.clone()) - (-t).exp()).abs() < 1e-5, "t = {t}");
    }
}

#[test]
fn gradients_flow_through_the_solver_steps() {
    let dev = cpu().autodiff();
    let y0 = tensor(vec![1.5], [1, 1], &dev).require_grad();
    // y(T) = y0 exp(-k T) for dy/dt = -k y; d y(T) / d y0 = exp(-k T)
    let k = 0.7;
    let field = move |_t: f64, y: Tensor<2>| y * -k;
    let y = rk4(field, y0.clone(), 0.0, 2.0, 20);
    let g = scalar(y0.grad(&y.sum().backward()).unwrap());
    assert!((g - (-k * 2.0f64).exp()).abs() < 1e-5, "{g}");
    let y0 = tensor(vec![1.5], [1, 1], &dev).require_grad();
    let (y, _) = dopri5(field, y0.clone(), 0.0, 2.0, &AdaptiveConfig::default()).unwrap();
    let g = scalar(y0.grad(&y.sum().backward()).unwrap());
    assert!((g - (-k * 2.0f64).exp()).abs() < 1e-4, "{g}");
}

#[test]
fn a_step_limit_is_an_error_not_a_wrong_answer() {
    let dev = cpu();
    let stiff = |_t: f64, y: Tensor<2>| y * -1e4;
    let cfg = AdaptiveConfig { max_steps: 20, ..AdaptiveConfig::default() };
    let e = dopri5(stiff, tensor(vec![1.0], [1, 1], &dev), 0.0, 10.0, &cfg).unwrap_err();
    assert!(matches!(e, Error::Diverged(_)) && e.to_string().contains("20 steps"), "{e}");
}
