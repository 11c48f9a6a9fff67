//! anny's phenotype sliders and the weights they give its 624 shape targets.
//!
//! Six sliders in `[0, 1]` (gender 0 male / 1 female, age, muscle, weight, height, proportions;
//! 0.5 is anny's default). Each slider gives piecewise-linear "hat" weights over its anchors
//! (age: newborn, baby, child, young, old at -1/3, 0, 1/3, 2/3, 1; the others evenly spaced in
//! `[0, 1]`); race is 1/3 each and the breast sliders stay at their defaults. A target's weight
//! is the product of the weights of the variations it is made of (its row of the mask).

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// Families of variations in anny's order, with their variation labels (26 in all).
pub const FAMILIES: [(&str, &[&str]); 9] = [
    ("race", &["african", "asian", "caucasian"]),
    ("gender", &["male", "female"]),
    ("age", &["newborn", "baby", "child", "young", "old"]),
    ("muscle", &["minmuscle", "averagemuscle", "maxmuscle"]),
    ("weight", &["minweight", "averageweight", "maxweight"]),
    ("height", &["minheight", "maxheight"]),
    ("proportions", &["idealproportions", "uncommonproportions"]),
    ("cupsize", &["mincup", "averagecup", "maxcup"]),
    ("firmness", &["minfirmness", "averagefirmness", "maxfirmness"]),
];

/// The number of variations (columns of the target mask).
pub const VARIATIONS: usize = 26;

/// The six phenotype sliders, each in `[0, 1]` (age is clamped to `[-1/3, 1]`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Phenotype {
    pub gender: f64,
    pub age: f64,
    pub muscle: f64,
    pub weight: f64,
    pub height: f64,
    pub proportions: f64,
}

impl Default for Phenotype {
    fn default() -> Self {
        Phenotype { gender: 0.5, age: 0.5, muscle: 0.5, weight: 0.5, height: 0.5, proportions: 0.5 }
    }
}

impl Phenotype {
    pub const LABELS: [&'static str; 6] =
        ["gender", "age", "muscle", "weight", "height", "proportions"];

    pub fn values(&self) -> [f64; 6] {
        [self.gender, self.age, self.muscle, self.weight, self.height, self.proportions]
    }

    pub fn from_values(v: [f64; 6]) -> Phenotype {
        Phenotype {
            gender: v[0],
            age: v[1],
            muscle: v[2],
            weight: v[3],
            height: v[4],
            proportions: v[5],
        }
    }

    /// Every slider must be finite and in `[0, 1]` (age may go down to -1/3, a newborn).
    pub fn validate(&self, at: &str) -> Result<()> {
        for (label, v) in Self::LABELS.iter().zip(self.values()) {
            let lo = if *label == "age" { -1.0 / 3.0 } else { 0.0 };
            if !(v.is_finite() && (lo..=1.0).contains(&v)) {
                return Err(Error::invalid(
                    at,
                    format!("phenotype {label} = {v}, expected a value in [{lo:.3}, 1]"),
                ));
            }
        }
        Ok(())
    }

    /// Hat weights of every variation in [`FAMILIES`] order (26 values).
    pub fn variation_weights(&self) -> [f64; VARIATIONS] {
        let mut out = [0.0; VARIATIONS];
        let mut col = 0;
        for (family, labels) in FAMILIES {
            let n = labels.len();
            let w: Vec<f64> = match family {
                "race" => vec![1.0 / 3.0; 3],
                "cupsize" | "firmness" => hat_weights(0.5, &anchors(family, n)),
                _ => {
                    let i = Self::LABELS.iter().position(|l| *l == family).expect("slider family");
                    hat_weights(self.values()[i], &anchors(family, n))
                }
            };
            out[col..col + n].copy_from_slice(&w);
            col += n;
        }
        out
    }

    /// Weight of each target: the product over its variations (mask row `k`, `VARIATIONS`
    /// columns of 0/1) of the variation weights.
    pub fn target_weights(&self, mask: &[f32]) -> Vec<f64> {
        let p = self.variation_weights();
        mask.chunks_exact(VARIATIONS)
            .map(|row| row.iter().zip(&p).map(|(&m, &w)| if m > 0.5 { w } else { 1.0 }).product())
            .collect()
    }
}

/// Anchor values of a family with `n` variations.
pub fn anchors(family: &str, n: usize) -> Vec<f64> {
    let (lo, hi) = if family == "age" { (-1.0 / 3.0, 1.0) } else { (0.0, 1.0) };
    (0..n).map(|i| lo + (hi - lo) * i as f64 / (n - 1) as f64).collect()
}

/// Piecewise-linear interpolation weights of `v` (clamped) over increasing `anchors`.
pub fn hat_weights(v: f64, anchors: &[f64]) -> Vec<f64> {
    let n = anchors.len();
    let v = v.clamp(anchors[0], anchors[n - 1]);
    // first anchor >= v, kept within 1..n-1
    let i = anchors.iter().position(|&a| a >= v).unwrap_or(n).clamp(1, n - 1);
    let alpha = (v - anchors[i - 1]) / (anchors[i] - anchors[i - 1]);
    let mut w = vec![0.0; n];
    w[i - 1] = 1.0 - alpha;
    w[i] = alpha;
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hat_weights_interpolate_between_neighbouring_anchors() {
        let age = anchors("age", 5);
        let close = |a: Vec<f64>, b: [f64; 5]| a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-12);
        assert!(close(hat_weights(0.5, &age), [0.0, 0.0, 0.5, 0.5, 0.0]));
        assert_eq!(hat_weights(-1.0, &age), vec![1.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(hat_weights(1.0, &age), vec![0.0, 0.0, 0.0, 0.0, 1.0]);
        let w = hat_weights(0.25, &anchors("muscle", 3));
        assert!((w[0] - 0.5).abs() < 1e-15 && (w[1] - 0.5).abs() < 1e-15);
        let p = Phenotype::default().variation_weights();
        assert!((p.iter().sum::<f64>() - 9.0).abs() < 1e-12, "each family sums to one");
        // a target made of (male, young) at gender 0.5, age 0.5 -> 0.5 * 0.5
        let mut mask = vec![0.0f32; VARIATIONS];
        mask[3] = 1.0; // male
        mask[8] = 1.0; // young
        assert!((Phenotype::default().target_weights(&mask)[0] - 0.25).abs() < 1e-15);
        assert!(Phenotype { height: 1.2, ..Default::default() }.validate("x").is_err());
    }
}
