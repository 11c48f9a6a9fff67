//! Training utilities: Adam/AdamW (burn), global-norm gradient clipping, EMA of parameters, and a
//! step helper that skips non-finite batches.

pub mod runner;

use std::collections::HashMap;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param, ParamId};
pub use burn::optim::{AdamConfig, AdamWConfig, GradientsParams, ModuleOptimizer};

use crate::backend::{Tensor, scalar};

/// Squared L2 norm of all gradients of `module` found in `grads`.
pub fn grad_norm<M: Module>(module: &M, grads: &GradientsParams) -> f64 {
    struct V<'a> {
        grads: &'a GradientsParams,
        acc: f64,
    }
    impl ModuleVisitor for V<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.get::<D>(p.id) {
                self.acc += scalar(g.powi_scalar(2).sum());
            }
        }
    }
    let mut v = V { grads, acc: 0.0 };
    module.visit(&mut v);
    v.acc.sqrt()
}

/// Scale every gradient of `module` by `factor`.
pub fn scale_grads<M: Module>(module: &M, grads: &mut GradientsParams, factor: f64) {
    struct V<'a> {
        grads: &'a mut GradientsParams,
        f: f64,
    }
    impl ModuleVisitor for V<'_> {
        fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
            if let Some(g) = self.grads.remove::<D>(p.id) {
                self.grads.register::<D>(p.id, g * self.f);
            }
        }
    }
    module.visit(&mut V { grads, f: factor });
}

/// Clip gradients to a global L2 norm of at most `max_norm`; returns the norm before clipping.
pub fn clip_grad_norm<M: Module>(module: &M, grads: &mut GradientsParams, max_norm: f64) -> f64 {
    let n = grad_norm(module, grads);
    if n.is_finite() && n > max_norm {
        scale_grads(module, grads, max_norm / (n + 1e-12));
    }
    n
}

/// Exponential moving average of a module's parameters (kept off the autodiff graph).
pub struct Ema<M: Module> {
    pub model: M,
    pub decay: f64,
    /// Updates before this count copy the parameters instead of averaging.
    pub start: usize,
    pub updates: usize,
}

impl<M: Module> Ema<M> {
    pub fn new(model: &M, decay: f64, start: usize) -> Self {
        // A detached copy. (Not `no_grad()`: on a lazily initialized module that would also
        // switch off gradients of the original, whose parameter cells the clone shares.)
        struct Detach;
        impl ModuleMapper for Detach {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let (id, t, mapper) = p.consume();
                Param::from_mapped_value(id, t.detach(), mapper)
            }
        }
        Self { model: model.clone().map(&mut Detach), decay, start, updates: 0 }
    }

    /// Blend the current parameters of `model` into the average.
    pub fn update(&mut self, model: &M) {
        struct Collect(HashMap<ParamId, Tensor<1>>);
        impl ModuleVisitor for Collect {
            fn visit_float<const D: usize>(&mut self, p: &Param<Tensor<D>>) {
                let v = p.val().detach();
                let n = v.shape().num_elements();
                self.0.insert(p.id, v.reshape([n]));
            }
        }
        struct Blend {
            cur: HashMap<ParamId, Tensor<1>>,
            decay: f64,
        }
        impl ModuleMapper for Blend {
            fn map_float<const D: usize>(&mut self, p: Param<Tensor<D>>) -> Param<Tensor<D>> {
                let Some(cur) = self.cur.remove(&p.id) else { return p };
                let d = self.decay;
                p.map(|old| {
                    let dims = old.dims();
                    (old.detach() * d + cur.reshape(dims) * (1.0 - d)).detach()
                })
            }
        }
        let mut c = Collect(HashMap::new());
        model.visit(&mut c);
        let decay = if self.updates < self.start { 0.0 } else { self.decay };
        let m = std::mem::replace(&mut self.model, model.clone());
        self.model = m.map(&mut Blend { cur: c.0, decay });
        self.updates += 1;
    }
}

/// What happened to one training batch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum StepOutcome {
    /// The optimizer stepped; the loss value and the gradient norm before clipping.
    Stepped { loss: f64, grad_norm: f64 },
    /// The loss or the gradients were not finite; the model was left unchanged.
    Skipped,
}

/// Owns a model and its optimizer; steps only on finite losses and gradients.
pub struct Stepper<M: Module> {
    model: Option<M>,
    pub optim: ModuleOptimizer,
    pub lr: f64,
    pub clip: Option<f64>,
    pub steps: usize,
    pub skipped: usize,
}

impl<M: Module> Stepper<M> {
    pub fn new(model: M, optim: ModuleOptimizer, lr: f64, clip: Option<f64>) -> Self {
        Self { model: Some(model), optim, lr, clip, steps: 0, skipped: 0 }
    }
    pub fn model(&self) -> &M {
        self.model.as_ref().expect("model present between steps")
    }
    /// Replace the model (for example after loading a checkpoint).
    pub fn set_model(&mut self, model: M) {
        self.model = Some(model);
    }
    /// Optimizer state as bytes (burnpack), for resumable checkpoints.
    pub fn optim_bytes(&self) -> crate::Result<Vec<u8>> {
        self.optim
            .into_bytes()
            .map(|b| b.to_vec())
            .map_err(|e| crate::Error::Encode(format!("optimizer state: {e}")))
    }
    /// Restore optimizer state written by [`Self::optim_bytes`].
    pub fn load_optim_bytes(&mut self, bytes: Vec<u8>, what: &str) -> crate::Result<()> {
        let o = std::mem::replace(&mut self.optim, AdamConfig::new().init());
        self.optim = o
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes))
            .map_err(|e| crate::Error::invalid(what, format!("corrupt optimizer state: {e}")))?;
        Ok(())
    }
    pub fn into_model(self) -> M {
        self.model.expect("model present between steps")
    }
    /// Backpropagate `loss` (built from [`Self::model`]) and step, or skip a non-finite batch.
    pub fn step(&mut self, loss: Tensor<1>) -> StepOutcome {
        let value = scalar(loss.clone());
        if !value.is_finite() {
            self.skipped += 1;
            return StepOutcome::Skipped;
        }
        let model = self.model.take().expect("model present between steps");
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let norm = match self.clip {
            Some(c) => clip_grad_norm(&model, &mut grads, c),
            None => grad_norm(&model, &grads),
        };
        if !norm.is_finite() {
            self.skipped += 1;
            self.model = Some(model);
            return StepOutcome::Skipped;
        }
        self.model = Some(self.optim.step(self.lr, model, grads));
        self.steps += 1;
        StepOutcome::Stepped { loss: value, grad_norm: norm }
    }
}
