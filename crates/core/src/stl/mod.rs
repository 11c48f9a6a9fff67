//! Signal temporal logic (STL): rules over trajectories with a differentiable robustness.
//!
//! A [`Formula`] is built from predicates on named signals (`speed <= 15`, `dist(goal) < 2`,
//! `gap_ahead >= 2 * speed`, or a bare signal such as `on_road` that is already a robustness)
//! with `not`, `and`, `or`, `implies`, `always[a,b]`, `eventually[a,b]` and `until[a,b]`.
//! [`parse`] reads the text syntax; [`Formula`]'s `Display` writes it back.
//!
//! Robustness ([`robustness`]) is evaluated on tensors, so it is differentiable with respect to
//! the signals and through them the trajectory that produced them:
//! - a predicate `lhs >= rhs` has robustness `lhs - rhs` at every step (`<=` the reverse;
//!   strict and non-strict comparisons are the same);
//! - `not` negates, `and`/`or` take the minimum/maximum of their parts;
//! - `always[a,b] f` at step t is the minimum of f over steps t+a ..= t+b, `eventually` the
//!   maximum; `f until[a,b] g` is the maximum over t' in t+a ..= t+b of
//!   min(g(t'), min of f over t ..= t').
//!
//! Invariants:
//! - Intervals count time steps of the signal, both ends included; a missing interval means
//!   from now to the end. Windows are cut at the end of the signal (the finite-trace
//!   semantics); over an empty window `always` holds and `eventually` fails, with robustness
//!   +/-[`EMPTY_WINDOW`].
//! - A formula is satisfied where its robustness is >= 0; [`Semantics::Exact`] gives the
//!   classic min/max robustness, [`Semantics::Smooth`] replaces each min/max by a log-sum-exp
//!   with a temperature (a smooth bound that tends to the exact value as it goes to 0).

mod eval;
mod parse;

pub use eval::{SignalSource, SignalTable, robustness, robustness_at_start};
pub use parse::parse;

use std::fmt;

use crate::{Error, Result};

/// Robustness of a window with no steps: `always` over it gives `+EMPTY_WINDOW`, `eventually`
/// `-EMPTY_WINDOW`.
pub const EMPTY_WINDOW: f64 = 1e6;

/// A signal a predicate reads: `speed`, or `dist(goal)` (a name and an argument).
#[derive(Clone, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct SignalRef {
    pub name: String,
    pub argument: Option<String>,
}

impl SignalRef {
    pub fn new(name: &str) -> SignalRef {
        SignalRef { name: name.to_string(), argument: None }
    }

    pub fn with_argument(name: &str, argument: &str) -> SignalRef {
        SignalRef { name: name.to_string(), argument: Some(argument.to_string()) }
    }
}

impl fmt::Display for SignalRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.argument {
            Some(a) => write!(f, "{}({a})", self.name),
            None => write!(f, "{}", self.name),
        }
    }
}

/// One term `coefficient * signal` of a [`Linear`] expression.
#[derive(Clone, Debug, PartialEq)]
pub struct LinearTerm {
    pub coefficient: f64,
    pub signal: SignalRef,
}

/// `constant + sum of coefficient * signal`: the robustness of a predicate.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct Linear {
    pub constant: f64,
    pub terms: Vec<LinearTerm>,
}

impl Linear {
    /// `self - other`, with the terms of one signal merged.
    pub fn minus(&self, other: &Linear) -> Linear {
        let mut out = self.clone();
        out.constant -= other.constant;
        for term in &other.terms {
            out.add_term(-term.coefficient, &term.signal);
        }
        out.terms.retain(|t| t.coefficient != 0.0);
        out
    }

    fn add_term(&mut self, coefficient: f64, signal: &SignalRef) {
        match self.terms.iter_mut().find(|t| &t.signal == signal) {
            Some(t) => t.coefficient += coefficient,
            None => self.terms.push(LinearTerm { coefficient, signal: signal.clone() }),
        }
    }
}

impl fmt::Display for Linear {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut first = true;
        for term in &self.terms {
            let c = term.coefficient;
            let sign = if c < 0.0 { "-" } else { "+" };
            match (first, c.abs() == 1.0) {
                (true, true) if c < 0.0 => write!(f, "-{}", term.signal)?,
                (true, true) => write!(f, "{}", term.signal)?,
                (true, false) => write!(f, "{c} * {}", term.signal)?,
                (false, true) => write!(f, " {sign} {}", term.signal)?,
                (false, false) => write!(f, " {sign} {} * {}", c.abs(), term.signal)?,
            }
            first = false;
        }
        if first {
            write!(f, "{}", self.constant)
        } else if self.constant != 0.0 {
            let sign = if self.constant < 0.0 { "-" } else { "+" };
            write!(f, " {sign} {}", self.constant.abs())
        } else {
            Ok(())
        }
    }
}

/// Steps `start ..= end` ahead of the current one; `end: None` runs to the end of the signal.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Interval {
    pub start: usize,
    pub end: Option<usize>,
}

impl Interval {
    /// From now to the end of the signal.
    pub const ALWAYS: Interval = Interval { start: 0, end: None };

    /// The offsets of the window that fall inside a signal of `len` steps, at step 0.
    fn offsets(&self, len: usize) -> std::ops::RangeInclusive<usize> {
        let last = len.saturating_sub(1);
        self.start..=self.end.unwrap_or(last).min(last)
    }
}

impl fmt::Display for Interval {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.end {
            _ if *self == Interval::ALWAYS => Ok(()),
            Some(end) => write!(f, "[{},{end}]", self.start),
            None => write!(f, "[{},inf]", self.start),
        }
    }
}

/// An STL formula. See the module documentation for the robustness of each form.
#[derive(Clone, Debug, PartialEq)]
pub enum Formula {
    /// Satisfied where the expression is >= 0; its value is the robustness.
    Predicate(Linear),
    Not(Box<Formula>),
    And(Vec<Formula>),
    Or(Vec<Formula>),
    Always {
        interval: Interval,
        body: Box<Formula>,
    },
    Eventually {
        interval: Interval,
        body: Box<Formula>,
    },
    /// `hold until[a,b] reach`.
    Until {
        interval: Interval,
        hold: Box<Formula>,
        reach: Box<Formula>,
    },
}

impl Formula {
    /// `a implies b`, written as `not a or b`.
    pub fn implies(a: Formula, b: Formula) -> Formula {
        Formula::Or(vec![Formula::Not(Box::new(a)), b])
    }

    /// Checks that every window fits in a signal of `steps` steps, evaluated at step 0:
    /// nested windows add up (`always[0,5](eventually[0,10](..))` reaches step 15), and a
    /// window that reaches past the last step is an error naming it. Open-ended windows
    /// (`always(..)`, `[a,inf]`) run to the end whatever the length and only need `a` inside.
    pub fn check_horizon(&self, steps: usize) -> Result<()> {
        self.check_reach(0, steps)
    }

    fn check_reach(&self, offset: usize, steps: usize) -> Result<()> {
        let inside = |interval: &Interval| {
            let reach = offset + interval.end.unwrap_or(interval.start);
            if reach + 1 > steps {
                return Err(Error::invalid(
                    format!("STL interval {interval} in '{self}'"),
                    format!(
                        "reaches step {reach}, past the horizon of {steps} steps (0..={})",
                        steps.saturating_sub(1)
                    ),
                ));
            }
            Ok(reach)
        };
        match self {
            Formula::Predicate(_) => Ok(()),
            Formula::Not(body) => body.check_reach(offset, steps),
            Formula::And(parts) | Formula::Or(parts) => {
                parts.iter().try_for_each(|p| p.check_reach(offset, steps))
            }
            Formula::Always { interval, body } | Formula::Eventually { interval, body } => {
                body.check_reach(inside(interval)?, steps)
            }
            Formula::Until { interval, hold, reach } => {
                let end = inside(interval)?;
                hold.check_reach(end, steps)?;
                reach.check_reach(end, steps)
            }
        }
    }

    /// Every signal the formula reads, sorted, each once.
    pub fn signals(&self) -> Vec<SignalRef> {
        let mut out = Vec::new();
        self.collect_signals(&mut out);
        out.sort();
        out.dedup();
        out
    }

    fn collect_signals(&self, out: &mut Vec<SignalRef>) {
        match self {
            Formula::Predicate(expr) => out.extend(expr.terms.iter().map(|t| t.signal.clone())),
            Formula::Not(body)
            | Formula::Always { body, .. }
            | Formula::Eventually { body, .. } => body.collect_signals(out),
            Formula::And(parts) | Formula::Or(parts) => {
                parts.iter().for_each(|p| p.collect_signals(out))
            }
            Formula::Until { hold, reach, .. } => {
                hold.collect_signals(out);
                reach.collect_signals(out);
            }
        }
    }
}

impl fmt::Display for Formula {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let join = |f: &mut fmt::Formatter<'_>, parts: &[Formula], op: &str| {
            write!(f, "(")?;
            for (i, p) in parts.iter().enumerate() {
                if i > 0 {
                    write!(f, " {op} ")?;
                }
                write!(f, "{p}")?;
            }
            write!(f, ")")
        };
        match self {
            Formula::Predicate(expr) => write!(f, "{expr} >= 0"),
            Formula::Not(body) => write!(f, "not ({body})"),
            Formula::And(parts) => join(f, parts, "and"),
            Formula::Or(parts) => join(f, parts, "or"),
            Formula::Always { interval, body } => write!(f, "always{interval}({body})"),
            Formula::Eventually { interval, body } => write!(f, "eventually{interval}({body})"),
            Formula::Until { interval, hold, reach } => {
                write!(f, "(({hold}) until{interval} ({reach}))")
            }
        }
    }
}

/// How min and max are taken.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Semantics {
    /// The classic robustness: exact minima and maxima (gradients reach one element).
    Exact,
    /// Log-sum-exp minima and maxima at this temperature (> 0, in the units of the signals):
    /// every element gets a share of the gradient, the bound loosens by at most
    /// `temperature * ln(n)` over n elements.
    Smooth { temperature: f64 },
}
