//! Optimizers over host vectors, for the small parameter sets of test-time optimization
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
