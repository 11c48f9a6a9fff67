//! Finite-difference gradient checks (central differences) for inputs and module parameters; used
//! by tests across crates.

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};

use crate::backend::{Device, Tensor, scalar, tensor_f64, to_vec_f64};

/// Relative error `|a - n| / max(|a|, |n|, floor)`; the floor keeps round-off on near-zero
/// gradients from counting.
pub fn rel_err(a: f64, n: f64, floor: f64) -> f64 {
    (a - n).abs() / a.abs().max(n.abs()).max(floor)
}

/// Indices to probe: all when `n >= len`, otherwise `n` evenly spread ones.
fn probe(len: usize, n: usize) -> Vec<usize> {
    if n >= len {
        (0..len).collect()
    } else {
        (0..n).map(|i| i * len / n + (i * 7919) % (len / n).max(1)).collect()
    }
}

/// Worst relative error between the autodiff gradient of `f` at `x` and central differences,
/// over up to `n_probe` coordinates. `device` must have autodiff enabled.
pub fn check_input<const D: usize>(
    device: &Device,
    x: Vec<f64>,
    shape: [usize; D],
    f: impl Fn(Tensor<D>) -> Tensor<1>,
    h: f64,
    n_probe: usize,
) -> f64 {
    let xt = tensor_f64(x.clone(), shape, device).require_grad();
    let loss = f(xt.clone());
    let grads = loss.backward();
    let g = to_vec_f64(xt.grad(&grads).expect("input gradient"));
    let mut worst: f64 = 0.0;
    for i in probe(x.len(), n_probe) {
        let mut xp = x.clone();
        xp[i] += h;
        let mut xm = x.clone();
        xm[i] -= h;
        let fp = scalar(f(tensor_f64(xp, shape, device)));
        let fm = scalar(f(tensor_f64(xm, shape, device)));
        let num = (fp - fm) / (2.0 * h);
        worst = worst.max(rel_err(g[i], num, 1e-4));
    }
    worst
}

/// Worst relative error of the parameter gradients of `module` under loss `f`, probing up to
/// `n_probe` entries of every parameter tensor. Returns (worst error, its parameter path).
pub fn check_params<M: Module>(
    module: &M,
    f: impl Fn(&M) -> Tensor<1>,
    h: f64,
    n_probe: usize,
) -> (f64, String) {
    struct Grads<'a> {
        grads: &'a burn::tensor::Gradients,
        path: Vec<String>,
        out: Vec<(String, Vec<f64>)>,
    }
    impl ModuleVisitor for Grads<'_> {
        fn enter_module(&mut self, name: &str, _: &str) {
            self.path.push(name.to_string());
        }
        fn exit_module(&mut self, _: &str, _: &str) {
            self.path.pop();
        }
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            let n = p.val().shape().num_elements();
            let g = p.val().grad(self.grads).map(to_vec_f64).unwrap_or_else(|| vec![0.0; n]);
            self.out.push((self.path.join("."), g));
        }
    }
    struct Perturb {
        target: usize,
        elem: usize,
        delta: f64,
        seen: usize,
    }
    impl ModuleMapper for Perturb {
        fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let k = self.seen;
            self.seen += 1;
            if k != self.target {
                return p;
            }
            let (e, d) = (self.elem, self.delta);
            p.map(|t| {
                let dims = t.dims();
                let dev = t.device();
                let mut v = to_vec_f64(t);
                v[e] += d;
                tensor_f64(v, dims, &dev)
            })
        }
    }
    let loss = f(module);
    let grads = loss.backward();
    let mut gv = Grads { grads: &grads, path: Vec::new(), out: Vec::new() };
    module.visit(&mut gv);
    let mut worst = (0.0f64, String::new());
    for (k, (name, g)) in gv.out.iter().enumerate() {
        for e in probe(g.len(), n_probe) {
            let plus = module.clone().map(&mut Perturb { target: k, elem: e, delta: h, seen: 0 });
            let minus = module.clone().map(&mut Perturb { target: k, elem: e, delta: -h, seen: 0 });
            let num = (scalar(f(&plus)) - scalar(f(&minus))) / (2.0 * h);
            let err = rel_err(g[e], num, 1e-4);
            if err > worst.0 {
                worst = (err, format!("{name}[{e}]: autodiff {} vs numeric {num}", g[e]));
            }
        }
    }
    worst
}
