//! Robustness of an STL formula on batched signals, as tensors (differentiable).

use std::collections::BTreeMap;

use super::{EMPTY_WINDOW, Formula, Interval, Linear, Semantics, SignalRef};
use crate::backend::Tensor;
use crate::{Error, Result};

/// Where a formula's signals come from: each a tensor `[batch, steps]`, all of one shape.
pub trait SignalSource {
    /// The values of `signal`; an error naming it when this source has no such signal.
    fn signal(&self, signal: &SignalRef) -> Result<Tensor<2>>;
}

/// Signals held in a table, for tests and for callers that compute them all up front.
#[derive(Default, Clone)]
pub struct SignalTable {
    signals: BTreeMap<SignalRef, Tensor<2>>,
}

impl SignalTable {
    pub fn new() -> SignalTable {
        SignalTable::default()
    }

    /// Adds (or replaces) a signal `[batch, steps]`.
    pub fn insert(&mut self, signal: SignalRef, values: Tensor<2>) {
        self.signals.insert(signal, values);
    }
}

impl SignalSource for SignalTable {
    fn signal(&self, signal: &SignalRef) -> Result<Tensor<2>> {
        self.signals.get(signal).cloned().ok_or_else(|| {
            let known: Vec<String> = self.signals.keys().map(|s| s.to_string()).collect();
            Error::invalid(
                format!("signal '{signal}'"),
                format!("unknown signal; known: {}", known.join(", ")),
            )
        })
    }
}

/// The robustness of `formula` at every step, `[batch, steps]` (see the module docs).
pub fn robustness(
    formula: &Formula,
    source: &impl SignalSource,
    semantics: Semantics,
) -> Result<Tensor<2>> {
    if let Semantics::Smooth { temperature } = semantics
        && !(temperature > 0.0 && temperature.is_finite())
    {
        return Err(Error::invalid(
            "STL temperature",
            format!("expected a positive number, got {temperature}"),
        ));
    }
    Evaluator { source, semantics, shape: None }.eval(formula)
}

/// The robustness of `formula` for the whole signal (at step 0), `[batch]`.
pub fn robustness_at_start(
    formula: &Formula,
    source: &impl SignalSource,
    semantics: Semantics,
) -> Result<Tensor<1>> {
    let r = robustness(formula, source, semantics)?;
    let [batch, _] = r.dims();
    Ok(r.narrow(1, 0, 1).reshape([batch]))
}

#[derive(Clone, Copy, PartialEq)]
enum Extremum {
    Min,
    Max,
}

impl Extremum {
    /// The value that never wins this extremum: what a step past the signal's end counts as.
    fn neutral(self) -> f64 {
        match self {
            Extremum::Min => EMPTY_WINDOW,
            Extremum::Max => -EMPTY_WINDOW,
        }
    }
}

struct Evaluator<'a, S: SignalSource> {
    source: &'a S,
    semantics: Semantics,
    /// `[batch, steps]` of the first signal read; every other must match it.
    shape: Option<([usize; 2], SignalRef)>,
}

impl<S: SignalSource> Evaluator<'_, S> {
    fn eval(&mut self, formula: &Formula) -> Result<Tensor<2>> {
        match formula {
            Formula::Predicate(expr) => self.predicate(expr),
            Formula::Not(body) => Ok(-self.eval(body)?),
            Formula::And(parts) => self.combine(parts, Extremum::Min),
            Formula::Or(parts) => self.combine(parts, Extremum::Max),
            Formula::Always { interval, body } => {
                let inner = self.eval(body)?;
                Ok(self.window(inner, *interval, Extremum::Min))
            }
            Formula::Eventually { interval, body } => {
                let inner = self.eval(body)?;
                Ok(self.window(inner, *interval, Extremum::Max))
            }
            Formula::Until { interval, hold, reach } => {
                let hold = self.eval(hold)?;
                let reach = self.eval(reach)?;
                Ok(self.until(hold, reach, *interval))
            }
        }
    }

    fn predicate(&mut self, expr: &Linear) -> Result<Tensor<2>> {
        let mut sum: Option<Tensor<2>> = None;
        for term in &expr.terms {
            let values = self.read(&term.signal)? * term.coefficient;
            sum = Some(match sum {
                Some(s) => s + values,
                None => values,
            });
        }
        match sum {
            Some(s) => Ok(s + expr.constant),
            None => Err(Error::invalid(
                format!("STL predicate '{expr} >= 0'"),
                "reads no signal (a constant is always or never true)",
            )),
        }
    }

    fn read(&mut self, signal: &SignalRef) -> Result<Tensor<2>> {
        let values = self.source.signal(signal)?;
        let dims = values.dims();
        match &self.shape {
            None => self.shape = Some((dims, signal.clone())),
            Some((shape, first)) if *shape != dims => {
                return Err(Error::invalid(
                    format!("signal '{signal}'"),
                    format!("has shape {dims:?}, but '{first}' has {shape:?} (all [batch, steps])"),
                ));
            }
            Some(_) => {}
        }
        Ok(values)
    }

    fn combine(&mut self, parts: &[Formula], extremum: Extremum) -> Result<Tensor<2>> {
        let values = parts.iter().map(|p| self.eval(p)).collect::<Result<Vec<_>>>()?;
        Ok(self.reduce(values, extremum))
    }

    /// The element-wise min or max of tensors of one shape.
    fn reduce(&self, mut values: Vec<Tensor<2>>, extremum: Extremum) -> Tensor<2> {
        if values.len() == 1 {
            return values.pop().unwrap();
        }
        let [batch, steps] = values[0].dims();
        let stack = Tensor::stack::<3>(values, 2);
        let reduced = match (self.semantics, extremum) {
            (Semantics::Exact, Extremum::Min) => stack.min_dim(2),
            (Semantics::Exact, Extremum::Max) => stack.max_dim(2),
            (Semantics::Smooth { temperature }, Extremum::Max) => soft_max(stack, temperature),
            (Semantics::Smooth { temperature }, Extremum::Min) => -soft_max(-stack, temperature),
        };
        reduced.reshape([batch, steps])
    }

    /// At each step t, the extremum of `values` over steps t+a ..= t+b inside the signal.
    fn window(&self, values: Tensor<2>, interval: Interval, extremum: Extremum) -> Tensor<2> {
        let [_, steps] = values.dims();
        let offsets = interval.offsets(steps);
        if offsets.is_empty() {
            return values.full_like(extremum.neutral());
        }
        let shifted = offsets.map(|k| shift(&values, k, extremum.neutral())).collect();
        self.reduce(shifted, extremum)
    }

    /// `hold until[a,b] reach`: the max over offsets k of min(reach(t+k), min of hold over
    /// t ..= t+k).
    fn until(&self, hold: Tensor<2>, reach: Tensor<2>, interval: Interval) -> Tensor<2> {
        let [_, steps] = hold.dims();
        let offsets = interval.offsets(steps);
        if offsets.is_empty() {
            return reach.full_like(Extremum::Max.neutral());
        }
        let mut held = hold.clone();
        let mut candidates = Vec::new();
        for k in 0..=*offsets.end() {
            if k > 0 {
                let next = shift(&hold, k, Extremum::Min.neutral());
                held = self.reduce(vec![held, next], Extremum::Min);
            }
            if offsets.contains(&k) {
                let reached = shift(&reach, k, Extremum::Max.neutral());
                candidates.push(self.reduce(vec![reached, held.clone()], Extremum::Min));
            }
        }
        self.reduce(candidates, Extremum::Max)
    }
}

/// `values` moved `k` steps earlier (entry t reads t+k), the last `k` steps filled with `fill`.
fn shift(values: &Tensor<2>, k: usize, fill: f64) -> Tensor<2> {
    let [_, steps] = values.dims();
    if k == 0 {
        return values.clone();
    }
    if k >= steps {
        return values.full_like(fill);
    }
    let ahead = values.clone().narrow(1, k, steps - k);
    let tail = values.clone().narrow(1, 0, k).full_like(fill);
    Tensor::cat(vec![ahead, tail], 1)
}

/// `temperature * log sum exp(x / temperature)` over the last axis, stabilized by the
/// (gradient-free) maximum. `[B, T, K]` -> `[B, T, 1]`.
fn soft_max(x: Tensor<3>, temperature: f64) -> Tensor<3> {
    let top = x.clone().detach().max_dim(2);
    ((x - top.clone()) / temperature).exp().sum_dim(2).log() * temperature + top
}

#[cfg(test)]
mod tests {
    use std::collections::HashMap;

    use super::*;
    use crate::backend::{cpu, tensor_f64, to_vec_f64};
    use crate::stl::parse;

    fn table(signals: &[(&str, Vec<Vec<f64>>)]) -> SignalTable {
        let mut t = SignalTable::new();
        for (name, rows) in signals {
            let (b, n) = (rows.len(), rows[0].len());
            let flat: Vec<f64> = rows.iter().flatten().copied().collect();
            t.insert(SignalRef::new(name), tensor_f64(flat, [b, n], &cpu()));
        }
        t
    }

    fn exact(text: &str, t: &SignalTable) -> Vec<f64> {
        to_vec_f64(robustness(&parse(text).unwrap(), t, Semantics::Exact).unwrap())
    }

    #[test]
    fn robustness_matches_hand_computed_values() {
        let t = table(&[("speed", vec![vec![1.0, 3.0, 2.0, 5.0, 4.0]])]);
        // 4 - speed = [3, 1, 2, -1, 0]; min over the next three steps, cut at the end.
        assert_eq!(exact("always[0,2](speed <= 4)", &t), vec![1.0, -1.0, -1.0, -1.0, 0.0]);
        // speed - 5 = [-4, -2, -3, 0, -1]; max over steps t+1 ..= t+3, empty at the last step.
        assert_eq!(
            exact("eventually[1,3](speed >= 5)", &t),
            vec![0.0, 0.0, 0.0, -1.0, -EMPTY_WINDOW]
        );
        // hold = 3 - speed = [2, 0, 1, -2, -1], reach = speed - 5; at step 0 the best t' is 1:
        // min(reach(1) = -2, min(hold(0), hold(1)) = 0) = -2.
        let until = exact("speed <= 3 until[0,4] speed >= 5", &t);
        assert_eq!(until[0], -2.0);
        assert_eq!(until[3], -2.0);
        assert_eq!(exact("not (speed >= 2)", &t), vec![1.0, -1.0, 0.0, -3.0, -2.0]);
        assert_eq!(exact("speed >= 2 and speed <= 4", &t), vec![-1.0, 1.0, 0.0, -1.0, 0.0]);
        assert_eq!(exact("speed <= 1 or speed >= 5", &t), vec![0.0, -2.0, -1.0, 0.0, -1.0]);
        let start =
            robustness_at_start(&parse("always(speed <= 6)").unwrap(), &t, Semantics::Exact);
        assert_eq!(to_vec_f64(start.unwrap()), vec![1.0]);
    }

    /// The semantics written out step by step on host vectors.
    fn reference(f: &Formula, s: &HashMap<SignalRef, Vec<f64>>, t: usize) -> f64 {
        let n = s.values().next().unwrap().len();
        let window = |i: &Interval| {
            let last = i.end.map_or(n - 1, |e| (t + e).min(n - 1));
            (t + i.start)..=last
        };
        match f {
            Formula::Predicate(e) => {
                e.constant + e.terms.iter().map(|x| x.coefficient * s[&x.signal][t]).sum::<f64>()
            }
            Formula::Not(b) => -reference(b, s, t),
            Formula::And(p) => p.iter().map(|p| reference(p, s, t)).fold(f64::INFINITY, f64::min),
            Formula::Or(p) => p.iter().map(|p| reference(p, s, t)).fold(-f64::INFINITY, f64::max),
            Formula::Always { interval, body } => {
                window(interval).map(|u| reference(body, s, u)).fold(EMPTY_WINDOW, f64::min)
            }
            Formula::Eventually { interval, body } => {
                window(interval).map(|u| reference(body, s, u)).fold(-EMPTY_WINDOW, f64::max)
            }
            Formula::Until { interval, hold, reach } => window(interval)
                .map(|u| {
                    let held = (t..=u).map(|v| reference(hold, s, v)).fold(EMPTY_WINDOW, f64::min);
                    reference(reach, s, u).min(held)
                })
                .fold(-EMPTY_WINDOW, f64::max),
        }
    }

    #[test]
    fn tensor_robustness_equals_the_step_by_step_definition() {
        let mut rng = motionkit_base::rng::Rng::new(7);
        let (batch, steps) = (3, 9);
        let rows = |rng: &mut motionkit_base::rng::Rng| -> Vec<Vec<f64>> {
            (0..batch).map(|_| (0..steps).map(|_| rng.uniform(-3.0, 3.0)).collect()).collect()
        };
        let (a, b) = (rows(&mut rng), rows(&mut rng));
        let t = table(&[("a", a.clone()), ("b", b.clone())]);
        let formulas = [
            "always[1,3](a <= 1) or eventually(b >= 2 * a)",
            "G(a >= -2 -> F[2,4](b > 0.5))",
            "(a <= 2 U[1,5] b >= 1) and not eventually[0,inf](a + b >= 4)",
            "F[0,2](G[1,2](a - b <= 0.3)) U b <= 0",
            "always[7,12](a >= 0)",
        ];
        for text in formulas {
            let f = parse(text).unwrap();
            let got = exact(text, &t);
            for row in 0..batch {
                let host: HashMap<SignalRef, Vec<f64>> =
                    [(SignalRef::new("a"), a[row].clone()), (SignalRef::new("b"), b[row].clone())]
                        .into();
                for step in 0..steps {
                    let want = reference(&f, &host, step);
                    let have = got[row * steps + step];
                    assert!(
                        (want - have).abs() < 1e-5 * want.abs().max(1.0),
                        "{text} row {row} step {step}: {have} vs {want}"
                    );
                }
            }
        }
    }

    #[test]
    fn smooth_robustness_bounds_and_tends_to_the_exact_one() {
        let mut rng = motionkit_base::rng::Rng::new(3);
        let rows: Vec<Vec<f64>> =
            (0..2).map(|_| (0..12).map(|_| rng.uniform(-2.0, 2.0)).collect()).collect();
        let t = table(&[("a", rows)]);
        let f = parse("eventually[0,5](a >= 1)").unwrap();
        let g = parse("always[0,5](a >= 1)").unwrap();
        let exact_f = to_vec_f64(robustness(&f, &t, Semantics::Exact).unwrap());
        let exact_g = to_vec_f64(robustness(&g, &t, Semantics::Exact).unwrap());
        for temperature in [0.5, 0.01] {
            let smooth = Semantics::Smooth { temperature };
            let sf = to_vec_f64(robustness(&f, &t, smooth).unwrap());
            let sg = to_vec_f64(robustness(&g, &t, smooth).unwrap());
            let (slack, eps) = (temperature * 6f64.ln() + 1e-5, 1e-5);
            for i in 0..sf.len() {
                assert!(sf[i] >= exact_f[i] - eps && sf[i] <= exact_f[i] + slack, "{i}");
                assert!(sg[i] <= exact_g[i] + eps && sg[i] >= exact_g[i] - slack, "{i}");
            }
        }
        let bad = robustness(&f, &t, Semantics::Smooth { temperature: 0.0 });
        assert!(bad.unwrap_err().to_string().contains("temperature"));
    }

    #[test]
    fn unknown_and_mismatched_signals_are_named() {
        let t = table(&[("a", vec![vec![0.0; 4]]), ("b", vec![vec![0.0; 5]])]);
        let e = robustness(&parse("c <= 1").unwrap(), &t, Semantics::Exact).unwrap_err();
        assert!(e.to_string().contains("signal 'c': unknown signal; known: a, b"), "{e}");
        let e = robustness(&parse("a <= b").unwrap(), &t, Semantics::Exact).unwrap_err();
        assert!(e.to_string().contains("'a': has shape [1, 4], but 'b' has [1, 5]"), "{e}");
    }
}
