//! The text syntax of STL rules.
//!
//! ```text
//! formula   := implies
//! implies   := or ("implies" | "->") implies | or
//! or        := and (("or" | "|" | "||") and)*
//! and       := until (("and" | "&" | "&&") until)*
//! until     := unary (("until" | "U") interval? unary)?
//! unary     := ("not" | "!") unary
//!            | ("always" | "G") interval? "(" formula ")"
//!            | ("eventually" | "F") interval? "(" formula ")"
//!            | "(" formula ")"
//!            | predicate
//! interval  := "[" INT "," (INT | "inf") "]"
//! predicate := expr (("<=" | "<" | ">=" | ">") expr)?     (no comparison: one bare signal)
//! expr      := ["-"] term (("+" | "-") term)*
//! term      := NUMBER | NUMBER "*" signal | signal "*" NUMBER | signal
//! signal    := NAME ["(" NAME ")"]
//! ```
//!
//! Examples: `always[0,20](speed <= 15)`, `eventually[10,20](dist(goal) < 2)`,
//! `always(gap_ahead >= 2 * speed + 1)`, `always(on_road) and always(no_collision)`.

use super::{Formula, Interval, Linear, SignalRef};
use crate::{Error, Result};

/// Parses a rule. Errors name the column and what was expected there.
pub fn parse(text: &str) -> Result<Formula> {
    let tokens = lex(text)?;
    let mut parser = Parser { text, tokens, at: 0 };
    let formula = parser.implies()?;
    match parser.peek() {
        None => Ok(formula),
        Some(_) => Err(parser.error("the end of the rule")),
    }
}

#[derive(Clone, Debug, PartialEq)]
enum Token {
    Name(String),
    Number(f64),
    Symbol(&'static str),
}

impl std::fmt::Display for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Token::Name(n) => write!(f, "'{n}'"),
            Token::Number(v) => write!(f, "the number {v}"),
            Token::Symbol(s) => write!(f, "'{s}'"),
        }
    }
}

/// Symbols, longest first so that `<=` is not read as `<`.
const SYMBOLS: [&str; 16] =
    ["<=", ">=", "&&", "||", "->", "(", ")", "[", "]", ",", "*", "+", "-", "<", ">", "!"];
const SINGLE: [&str; 2] = ["&", "|"];

/// Tokens with the byte column each starts at.
fn lex(text: &str) -> Result<Vec<(Token, usize)>> {
    let mut out = Vec::new();
    let bytes = text.as_bytes();
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i] as char;
        if c.is_whitespace() {
            i += 1;
        } else if c.is_ascii_digit() || c == '.' {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_digit() || bytes[i] == b'.') {
                i += 1;
            }
            if i < bytes.len() && (bytes[i] == b'e' || bytes[i] == b'E') {
                i += 1;
                if i < bytes.len() && (bytes[i] == b'-' || bytes[i] == b'+') {
                    i += 1;
                }
                while i < bytes.len() && bytes[i].is_ascii_digit() {
                    i += 1;
                }
            }
            let word = &text[start..i];
            let value = word.parse::<f64>().map_err(|_| {
                Error::invalid(
                    format!("rule '{text}'"),
                    format!("column {}: bad number '{word}'", start + 1),
                )
            })?;
            out.push((Token::Number(value), start));
        } else if c.is_ascii_alphabetic() || c == '_' {
            let start = i;
            while i < bytes.len() && (bytes[i].is_ascii_alphanumeric() || bytes[i] == b'_') {
                i += 1;
            }
            out.push((Token::Name(text[start..i].to_string()), start));
        } else if let Some(s) = SYMBOLS.iter().chain(&SINGLE).find(|s| text[i..].starts_with(**s)) {
            out.push((Token::Symbol(s), i));
            i += s.len();
        } else {
            return Err(Error::invalid(
                format!("rule '{text}'"),
                format!("column {}: unexpected character '{c}'", i + 1),
            ));
        }
    }
    Ok(out)
}

struct Parser<'a> {
    text: &'a str,
    tokens: Vec<(Token, usize)>,
    at: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<&Token> {
        self.tokens.get(self.at).map(|(t, _)| t)
    }

    fn error(&self, expected: &str) -> Error {
        let found = match self.tokens.get(self.at) {
            Some((token, column)) => {
                format!("column {}: expected {expected}, found {token}", column + 1)
            }
            None => format!("at the end: expected {expected}"),
        };
        Error::invalid(format!("rule '{}'", self.text), found)
    }

    /// Consumes the next token if it is one of `words` (names or symbols).
    fn accept(&mut self, words: &[&str]) -> bool {
        let hit = match self.peek() {
            Some(Token::Name(n)) => words.contains(&n.as_str()),
            Some(Token::Symbol(s)) => words.contains(s),
            _ => false,
        };
        if hit {
            self.at += 1;
        }
        hit
    }

    fn expect(&mut self, symbol: &'static str) -> Result<()> {
        if self.accept(&[symbol]) { Ok(()) } else { Err(self.error(&format!("'{symbol}'"))) }
    }

    fn implies(&mut self) -> Result<Formula> {
        let premise = self.or()?;
        if self.accept(&["implies", "->"]) {
            Ok(Formula::implies(premise, self.implies()?))
        } else {
            Ok(premise)
        }
    }

    fn or(&mut self) -> Result<Formula> {
        let mut parts = vec![self.and()?];
        while self.accept(&["or", "|", "||"]) {
            parts.push(self.and()?);
        }
        Ok(if parts.len() == 1 { parts.pop().unwrap() } else { Formula::Or(parts) })
    }

    fn and(&mut self) -> Result<Formula> {
        let mut parts = vec![self.until()?];
        while self.accept(&["and", "&", "&&"]) {
            parts.push(self.until()?);
        }
        Ok(if parts.len() == 1 { parts.pop().unwrap() } else { Formula::And(parts) })
    }

    fn until(&mut self) -> Result<Formula> {
        let hold = self.unary()?;
        if !self.accept(&["until", "U"]) {
            return Ok(hold);
        }
        let interval = self.interval()?;
        let reach = self.unary()?;
        Ok(Formula::Until { interval, hold: Box::new(hold), reach: Box::new(reach) })
    }

    fn unary(&mut self) -> Result<Formula> {
        if self.accept(&["not", "!"]) {
            return Ok(Formula::Not(Box::new(self.unary()?)));
        }
        if self.accept(&["always", "G"]) {
            let (interval, body) = self.temporal_body()?;
            return Ok(Formula::Always { interval, body });
        }
        if self.accept(&["eventually", "F"]) {
            let (interval, body) = self.temporal_body()?;
            return Ok(Formula::Eventually { interval, body });
        }
        if self.accept(&["("]) {
            let inner = self.implies()?;
            self.expect(")")?;
            return Ok(inner);
        }
        self.predicate()
    }

    fn temporal_body(&mut self) -> Result<(Interval, Box<Formula>)> {
        let interval = self.interval()?;
        self.expect("(")?;
        let body = self.implies()?;
        self.expect(")")?;
        Ok((interval, Box::new(body)))
    }

    /// `[a,b]`, or nothing (from now to the end).
    fn interval(&mut self) -> Result<Interval> {
        if !self.accept(&["["]) {
            return Ok(Interval::ALWAYS);
        }
        let start = self.step("the first step of the interval")?;
        self.expect(",")?;
        let end = if self.accept(&["inf"]) {
            None
        } else {
            Some(self.step("the last step of the interval (or inf)")?)
        };
        if let Some(end) = end
            && end < start
        {
            self.at -= 1;
            return Err(self.error(&format!("a last step >= the first ({start})")));
        }
        self.expect("]")?;
        Ok(Interval { start, end })
    }

    fn step(&mut self, what: &str) -> Result<usize> {
        match self.peek() {
            Some(Token::Number(v)) if *v >= 0.0 && v.fract() == 0.0 => {
                let v = *v as usize;
                self.at += 1;
                Ok(v)
            }
            _ => Err(self.error(&format!("{what}, a whole number of steps"))),
        }
    }

    fn predicate(&mut self) -> Result<Formula> {
        let start = self.at;
        let lhs = self.expr()?;
        let rhs_minus_lhs = if self.accept(&["<=", "<"]) {
            true
        } else if self.accept(&[">=", ">"]) {
            false
        } else {
            let bare = lhs.constant == 0.0
                && lhs.terms.len() == 1
                && lhs.terms[0].coefficient == 1.0
                && self.at == start + bare_signal_len(&lhs.terms[0].signal);
            if bare {
                return Ok(Formula::Predicate(lhs));
            }
            return Err(self.error("a comparison (<=, <, >=, >)"));
        };
        let rhs = self.expr()?;
        Ok(Formula::Predicate(if rhs_minus_lhs { rhs.minus(&lhs) } else { lhs.minus(&rhs) }))
    }

    fn expr(&mut self) -> Result<Linear> {
        let mut out = Linear::default();
        let mut sign = if self.accept(&["-"]) { -1.0 } else { 1.0 };
        loop {
            self.term(sign, &mut out)?;
            if self.accept(&["+"]) {
                sign = 1.0;
            } else if self.accept(&["-"]) {
                sign = -1.0;
            } else {
                return Ok(out);
            }
        }
    }

    fn term(&mut self, sign: f64, out: &mut Linear) -> Result<()> {
        match self.peek().cloned() {
            Some(Token::Number(v)) => {
                self.at += 1;
                if self.accept(&["*"]) {
                    let signal = self.signal()?;
                    out.add_term(sign * v, &signal);
                } else {
                    out.constant += sign * v;
                }
                Ok(())
            }
            Some(Token::Name(_)) => {
                let signal = self.signal()?;
                let coefficient = if self.accept(&["*"]) {
                    match self.peek() {
                        Some(Token::Number(v)) => {
                            let v = *v;
                            self.at += 1;
                            v
                        }
                        _ => {
                            return Err(
                                self.error("a number (a signal is scaled by constants only)")
                            );
                        }
                    }
                } else {
                    1.0
                };
                out.add_term(sign * coefficient, &signal);
                Ok(())
            }
            _ => Err(self.error("a signal, a number, '(', 'not', 'always' or 'eventually'")),
        }
    }

    fn signal(&mut self) -> Result<SignalRef> {
        let name = match self.peek() {
            Some(Token::Name(n)) if !is_keyword(n) => n.clone(),
            _ => return Err(self.error("a signal name")),
        };
        self.at += 1;
        if !self.accept(&["("]) {
            return Ok(SignalRef::new(&name));
        }
        let argument = match self.peek() {
            Some(Token::Name(a)) => a.clone(),
            _ => return Err(self.error(&format!("the argument of {name}(...)"))),
        };
        self.at += 1;
        self.expect(")")?;
        Ok(SignalRef::with_argument(&name, &argument))
    }
}

/// Tokens a bare signal takes: `name` or `name ( arg )`.
fn bare_signal_len(signal: &SignalRef) -> usize {
    if signal.argument.is_some() { 4 } else { 1 }
}

fn is_keyword(word: &str) -> bool {
    matches!(
        word,
        "not"
            | "and"
            | "or"
            | "implies"
            | "always"
            | "eventually"
            | "until"
            | "G"
            | "F"
            | "U"
            | "inf"
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::stl::LinearTerm;

    fn pred(constant: f64, terms: &[(f64, &str)]) -> Formula {
        Formula::Predicate(Linear {
            constant,
            terms: terms
                .iter()
                .map(|(c, n)| LinearTerm { coefficient: *c, signal: SignalRef::new(n) })
                .collect(),
        })
    }

    #[test]
    fn predicates_become_a_linear_robustness() {
        assert_eq!(parse("speed <= 15").unwrap(), pred(15.0, &[(-1.0, "speed")]));
        assert_eq!(parse("speed > 3").unwrap(), pred(-3.0, &[(1.0, "speed")]));
        assert_eq!(
            parse("gap_ahead >= 2 * speed + 1").unwrap(),
            pred(-1.0, &[(1.0, "gap_ahead"), (-2.0, "speed")])
        );
        assert_eq!(parse("speed*3 - speed >= 0").unwrap(), pred(0.0, &[(2.0, "speed")]));
        assert_eq!(parse("on_road").unwrap(), pred(0.0, &[(1.0, "on_road")]));
        let goal = parse("dist(goal) < 2").unwrap();
        assert_eq!(goal.signals(), vec![SignalRef::with_argument("dist", "goal")]);
    }

    #[test]
    fn operators_nest_with_their_precedence() {
        let f = parse(
            "always[0,20](speed <= 15) and eventually[10,inf](dist(goal) < 2) or not on_road",
        )
        .unwrap();
        let Formula::Or(parts) = &f else { panic!("{f:?}") };
        assert!(matches!(&parts[1], Formula::Not(_)));
        let Formula::And(inner) = &parts[0] else { panic!("{f:?}") };
        assert!(matches!(
            &inner[0],
            Formula::Always { interval: Interval { start: 0, end: Some(20) }, .. }
        ));
        assert!(matches!(
            &inner[1],
            Formula::Eventually { interval: Interval { start: 10, end: None }, .. }
        ));
        let u = parse("G(speed <= 1 U[2,5] speed >= 3)").unwrap();
        let Formula::Always { body, .. } = &u else { panic!("{u:?}") };
        assert!(matches!(
            **body,
            Formula::Until { interval: Interval { start: 2, end: Some(5) }, .. }
        ));
        let imp = parse("a >= 1 -> b >= 1").unwrap();
        assert!(matches!(&imp, Formula::Or(p) if matches!(p[0], Formula::Not(_))));
    }

    #[test]
    fn display_parses_back_to_the_same_formula() {
        for text in [
            "always[0,20](speed <= 15)",
            "eventually[10,20](dist(goal) < 2) && always(on_road)",
            "always(gap_ahead >= 2 * speed) or not (speed >= 4 until[1,3] speed <= 2.5)",
            "-speed - 1.5 * accel + 3 >= 0",
        ] {
            let f = parse(text).unwrap();
            assert_eq!(parse(&f.to_string()).unwrap(), f, "{text} -> {f}");
        }
    }

    #[test]
    fn windows_past_the_horizon_are_named() {
        for ok in
            ["always[0,19](speed <= 15)", "eventually[0,9](always[0,10](a >= 0))", "G(a >= 0)"]
        {
            parse(ok).unwrap().check_horizon(20).unwrap();
        }
        let e = parse("eventually[10,20](dist(goal) < 2)").unwrap().check_horizon(20).unwrap_err();
        assert!(e.to_string().contains("interval [10,20]"), "{e}");
        assert!(e.to_string().contains("reaches step 20, past the horizon of 20 steps (0..=19)"));
        let nested = parse("always[0,5](eventually[0,15](a >= 0))").unwrap();
        assert!(nested.check_horizon(20).unwrap_err().to_string().contains("reaches step 20"));
        let open = parse("always[25,inf](a >= 0)").unwrap();
        assert!(open.check_horizon(20).unwrap_err().to_string().contains("reaches step 25"));
        let until = parse("a >= 0 U[2,8] (b >= 0 U[0,12] a >= 1)").unwrap();
        assert!(until.check_horizon(20).unwrap_err().to_string().contains("reaches step 20"));
        until.check_horizon(21).unwrap();
    }

    #[test]
    fn errors_name_the_column_and_what_was_expected() {
        let cases = [
            ("always[0,20](speed <= 15", "at the end: expected ')'"),
            ("always[5,2](speed <= 15)", "column 10: expected a last step >= the first (5)"),
            ("speed <= 15 )", "column 13: expected the end of the rule"),
            ("speed", ""),
            ("speed + 1", "expected a comparison"),
            ("speed * speed <= 1", "expected a number"),
            ("always[0.5,2](speed <= 1)", "whole number of steps"),
            ("speed <= 1 $", "column 12: unexpected character '$'"),
        ];
        for (text, wanted) in cases {
            match parse(text) {
                Ok(f) if wanted.is_empty() => assert_eq!(f, pred(0.0, &[(1.0, "speed")])),
                Ok(f) => panic!("{text} parsed as {f:?}"),
                Err(e) => {
                    let msg = e.to_string();
                    assert!(msg.contains(wanted) && msg.contains(text), "{text}: {msg}");
                }
            }
        }
    }
}
