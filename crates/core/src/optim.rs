//! Optimizers over host vectors, for the parameter sets of test-time optimization
//! (latents, control profiles), where the gradient comes back from one backward pass.

/// Adam on a host vector, updating only the entries a mask selects and skipping non-finite
/// gradient entries.
pub struct HostAdam {
    m: Vec<f32>,
    v: Vec<f32>,
    t: i32,
    lr: f64,
}

impl HostAdam {
    pub fn new(len: usize, lr: f64) -> HostAdam {
        HostAdam { m: vec![0.0; len], v: vec![0.0; len], t: 0, lr }
    }

    /// One step on `x` with gradient `g`; entries where `mask` is 0 are left alone.
    pub fn step(&mut self, x: &mut [f32], g: &[f32], mask: &[f32]) {
        self.t += 1;
        let (b1, b2, eps) = (0.9f32, 0.999f32, 1e-8f32);
        let c1 = 1.0 - b1.powi(self.t);
        let c2 = 1.0 - b2.powi(self.t);
        for i in 0..x.len() {
            if mask[i] == 0.0 || !g[i].is_finite() {
                continue;
            }
            self.m[i] = b1 * self.m[i] + (1.0 - b1) * g[i];
            self.v[i] = b2 * self.v[i] + (1.0 - b2) * g[i] * g[i];
            x[i] -= (self.lr as f32) * (self.m[i] / c1) / ((self.v[i] / c2).sqrt() + eps);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::HostAdam;

    #[test]
    fn minimizes_a_quadratic_on_the_masked_entries_only() {
        let mut x = vec![3.0f32, -2.0, 5.0];
        let mut adam = HostAdam::new(3, 0.1);
        for _ in 0..500 {
            let g: Vec<f32> = x.iter().map(|v| 2.0 * v).collect();
            adam.step(&mut x, &g, &[1.0, 1.0, 0.0]);
        }
        assert!(x[0].abs() < 1e-2 && x[1].abs() < 1e-2, "{x:?}");
        assert_eq!(x[2], 5.0);
        // a non-finite gradient entry leaves its parameter unchanged
        let before = x[0];
        adam.step(&mut x, &[f32::NAN, 0.0, 0.0], &[1.0, 1.0, 1.0]);
        assert_eq!(x[0], before);
    }
}

/// How L-BFGS picks its step along the search direction.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LineSearch {
    /// A step of `lr` (the first iteration scaled by `1 / |g|_1`).
    Fixed,
    /// A step satisfying the strong Wolfe conditions (sufficient decrease `c1 = 1e-4`,
    /// curvature `c2 = 0.9`), by bracketing and cubic interpolation (Nocedal and Wright, 3.5).
    StrongWolfe,
}

/// L-BFGS settings (defaults as the common PyTorch ones, with the strong Wolfe search).
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LbfgsConfig {
    pub lr: f64,
    /// Iterations (direction updates) at most.
    pub max_iters: usize,
    /// Function evaluations at most (`max_iters * 5 / 4` when 0).
    pub max_evals: usize,
    /// Stop when every gradient entry is at most this in magnitude.
    pub tolerance_grad: f64,
    /// Stop when the step or the change of the value is below this.
    pub tolerance_change: f64,
    /// Correction pairs kept.
    pub history: usize,
    pub line_search: LineSearch,
}

impl Default for LbfgsConfig {
    fn default() -> Self {
        LbfgsConfig {
            lr: 1.0,
            max_iters: 20,
            max_evals: 0,
            tolerance_grad: 1e-7,
            tolerance_change: 1e-9,
            history: 100,
            line_search: LineSearch::StrongWolfe,
        }
    }
}

/// Why a minimization stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Termination {
    /// The gradient is below `tolerance_grad`.
    Gradient,
    /// The step or the change of the value is below `tolerance_change`.
    Stalled,
    IterationLimit,
    EvaluationLimit,
    /// The value or the gradient became non-finite; `x` is the last finite point.
    NonFinite,
}

/// The result of [`lbfgs`].
#[derive(Clone, Debug)]
pub struct LbfgsReport {
    pub value: f64,
    pub iterations: usize,
    pub evaluations: usize,
    pub termination: Termination,
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

fn max_abs(a: &[f64]) -> f64 {
    a.iter().fold(0.0, |m, v| m.max(v.abs()))
}

/// The minimizer of the cubic through `(x1, f1, g1)` and `(x2, f2, g2)`, clamped to `bounds`
/// (default: the interval between the points); the midpoint when the cubic has no minimum.
fn cubic_minimum(p1: (f64, f64, f64), p2: (f64, f64, f64), bounds: Option<(f64, f64)>) -> f64 {
    let ((x1, f1, g1), (x2, f2, g2)) = (p1, p2);
    let (lo, hi) = bounds.unwrap_or(if x1 <= x2 { (x1, x2) } else { (x2, x1) });
    let d1 = g1 + g2 - 3.0 * (f1 - f2) / (x1 - x2);
    let d2_square = d1 * d1 - g1 * g2;
    if d2_square < 0.0 || !d2_square.is_finite() {
        return (lo + hi) / 2.0;
    }
    let d2 = d2_square.sqrt();
    let min_pos = if x1 <= x2 {
        x2 - (x2 - x1) * ((g2 + d2 - d1) / (g2 - g1 + 2.0 * d2))
    } else {
        x1 - (x1 - x2) * ((g1 + d2 - d1) / (g1 - g2 + 2.0 * d2))
    };
    if min_pos.is_finite() { min_pos.clamp(lo, hi) } else { (lo + hi) / 2.0 }
}

/// An objective for L-BFGS: the value and the gradient at a point.
type Objective<'a> = dyn FnMut(&[f64]) -> (f64, Vec<f64>) + 'a;

/// A point on the search line: step, value, gradient and directional derivative.
#[derive(Clone)]
struct LinePoint {
    t: f64,
    f: f64,
    g: Vec<f64>,
    gtd: f64,
}

/// The strong Wolfe line search from `x` along `d`, starting with step `t`. Returns the accepted
/// point and the evaluations used.
fn strong_wolfe(
    eval: &mut Objective,
    x: &[f64],
    d: &[f64],
    t: f64,
    start: &LinePoint,
    tolerance_change: f64,
) -> (LinePoint, usize) {
    const C1: f64 = 1e-4;
    const C2: f64 = 0.9;
    const MAX_EVALS: usize = 25;
    let d_norm = max_abs(d);
    let mut evaluate = |t: f64| {
        let xt: Vec<f64> = x.iter().zip(d).map(|(a, b)| a + t * b).collect();
        let (f, g) = eval(&xt);
        let gtd = dot(&g, d);
        LinePoint { t, f, g, gtd }
    };
    let armijo = |p: &LinePoint| p.f > start.f + C1 * p.t * start.gtd;
    let curvature = |p: &LinePoint| p.gtd.abs() <= -C2 * start.gtd;
    let mut prev = LinePoint { t: 0.0, ..start.clone() };
    let mut cur = evaluate(t);
    let mut evals = 1;
    // bracketing: find an interval holding a point that satisfies both conditions
    let mut bracket: Vec<LinePoint> = loop {
        if !cur.f.is_finite() || armijo(&cur) || (evals > 1 && cur.f >= prev.f) {
            break vec![prev, cur];
        }
        if curvature(&cur) {
            return (cur, evals);
        }
        if cur.gtd >= 0.0 {
            break vec![prev, cur];
        }
        if evals >= MAX_EVALS {
            return (cur, evals);
        }
        let (min_step, max_step) = (cur.t + 0.01 * (cur.t - prev.t), cur.t * 10.0);
        let next_t = cubic_minimum(
            (prev.t, prev.f, prev.gtd),
            (cur.t, cur.f, cur.gtd),
            Some((min_step, max_step)),
        );
        prev = cur;
        cur = evaluate(next_t);
        evals += 1;
    };
    // zoom: shrink the bracket until a point satisfies both conditions
    let mut insufficient = false;
    let (mut low, mut high) = if bracket[0].f <= bracket[1].f { (0, 1) } else { (1, 0) };
    while evals < MAX_EVALS {
        let (a, b) = (&bracket[0], &bracket[1]);
        if (b.t - a.t).abs() * d_norm < tolerance_change {
            break;
        }
        let mut t = cubic_minimum((a.t, a.f, a.gtd), (b.t, b.f, b.gtd), None);
        let (lo, hi) = (a.t.min(b.t), a.t.max(b.t));
        let eps = 0.1 * (hi - lo);
        if (hi - t).min(t - lo) < eps {
            // too close to an end: move away from it unless the last try made progress
            if insufficient || t >= hi || t <= lo {
                t = if (t - hi).abs() < (t - lo).abs() { hi - eps } else { lo + eps };
                insufficient = false;
            } else {
                insufficient = true;
            }
        } else {
            insufficient = false;
        }
        let p = evaluate(t);
        evals += 1;
        if !p.f.is_finite() || armijo(&p) || p.f >= bracket[low].f {
            bracket[high] = p;
            (low, high) = if bracket[0].f <= bracket[1].f { (0, 1) } else { (1, 0) };
        } else {
            let done = curvature(&p);
            if !done && p.gtd * (bracket[high].t - bracket[low].t) >= 0.0 {
                bracket[high] = bracket[low].clone();
            }
            bracket[low] = p;
            if done {
                break;
            }
        }
    }
    (bracket.swap_remove(low), evals)
}

/// Minimize `eval` (value and gradient at a point) from `x` by L-BFGS; `x` ends at the last
/// accepted point.
pub fn lbfgs(
    mut eval: impl FnMut(&[f64]) -> (f64, Vec<f64>),
    x: &mut [f64],
    cfg: &LbfgsConfig,
) -> LbfgsReport {
    let max_evals = if cfg.max_evals == 0 { cfg.max_iters * 5 / 4 } else { cfg.max_evals }.max(1);
    let (mut f, mut g) = eval(x);
    let mut evals = 1;
    let report = |value, iterations, evaluations, termination| LbfgsReport {
        value,
        iterations,
        evaluations,
        termination,
    };
    if !f.is_finite() || g.iter().any(|v| !v.is_finite()) {
        return report(f, 0, evals, Termination::NonFinite);
    }
    if max_abs(&g) <= cfg.tolerance_grad {
        return report(f, 0, evals, Termination::Gradient);
    }
    // correction pairs (s, y, 1 / y.s), oldest first
    let mut pairs: std::collections::VecDeque<(Vec<f64>, Vec<f64>, f64)> = Default::default();
    let mut h_diag = 1.0;
    let mut d: Vec<f64> = g.iter().map(|v| -v).collect();
    let mut t = 0.0;
    let mut g_prev = g.clone();
    for iteration in 1..=cfg.max_iters {
        if iteration > 1 {
            let y: Vec<f64> = g.iter().zip(&g_prev).map(|(a, b)| a - b).collect();
            let s: Vec<f64> = d.iter().map(|v| v * t).collect();
            let ys = dot(&y, &s);
            if ys > 1e-10 {
                if pairs.len() == cfg.history.max(1) {
                    pairs.pop_front();
                }
                h_diag = ys / dot(&y, &y);
                pairs.push_back((s, y, 1.0 / ys));
            }
            // two-loop recursion: d = -H g
            let mut q: Vec<f64> = g.iter().map(|v| -v).collect();
            let mut alpha = vec![0.0; pairs.len()];
            for (i, (s, y, rho)) in pairs.iter().enumerate().rev() {
                alpha[i] = dot(s, &q) * rho;
                q.iter_mut().zip(y).for_each(|(qv, yv)| *qv -= alpha[i] * yv);
            }
            d = q.iter().map(|v| v * h_diag).collect();
            for (i, (s, y, rho)) in pairs.iter().enumerate() {
                let beta = dot(y, &d) * rho;
                d.iter_mut().zip(s).for_each(|(dv, sv)| *dv += sv * (alpha[i] - beta));
            }
        }
        g_prev = g.clone();
        let f_prev = f;
        t = if iteration == 1 {
            (1.0f64).min(1.0 / g.iter().map(|v| v.abs()).sum::<f64>()) * cfg.lr
        } else {
            cfg.lr
        };
        let gtd = dot(&g, &d);
        if gtd > -cfg.tolerance_change {
            return report(f, iteration - 1, evals, Termination::Stalled);
        }
        let (f_new, g_new, used) = match cfg.line_search {
            LineSearch::StrongWolfe => {
                let start = LinePoint { t: 0.0, f, g: g.clone(), gtd };
                let (p, used) = strong_wolfe(&mut eval, x, &d, t, &start, cfg.tolerance_change);
                t = p.t;
                (p.f, p.g, used)
            }
            LineSearch::Fixed => {
                let xt: Vec<f64> = x.iter().zip(&d).map(|(a, b)| a + t * b).collect();
                let (f, g) = eval(&xt);
                (f, g, 1)
            }
        };
        evals += used;
        if !f_new.is_finite() || g_new.iter().any(|v| !v.is_finite()) {
            return report(f, iteration, evals, Termination::NonFinite);
        }
        x.iter_mut().zip(&d).for_each(|(xv, dv)| *xv += t * dv);
        (f, g) = (f_new, g_new);
        if max_abs(&g) <= cfg.tolerance_grad {
            return report(f, iteration, evals, Termination::Gradient);
        }
        if max_abs(&d) * t.abs() <= cfg.tolerance_change
            || (f - f_prev).abs() < cfg.tolerance_change
        {
            return report(f, iteration, evals, Termination::Stalled);
        }
        if evals >= max_evals {
            return report(f, iteration, evals, Termination::EvaluationLimit);
        }
    }
    report(f, cfg.max_iters, evals, Termination::IterationLimit)
}
