//! Scenario metrics of Tables 4.1 and 4.2 (trajectories at the scene rate, map frame).

use motionkit_geometry::wrap_angle;

use crate::planner::State;

/// Mean absolute forward acceleration `|ds/dt|` over the trajectory, starting from the state
/// `start` (the last past frame), up to and including frame `until` if given.
pub fn forward_accel(start: State, traj: &[State], dt: f64, until: Option<usize>) -> f64 {
    let end = until.map(|u| (u + 1).min(traj.len())).unwrap_or(traj.len());
    if end == 0 {
        return 0.0;
    }
    let mut prev = start[3];
    let mut acc = 0.0;
    for s in &traj[..end] {
        acc += (s[3] - prev).abs() / dt;
        prev = s[3];
    }
    acc / end as f64
}

/// Mean magnitude of the total (forward and lateral) acceleration: forward from the change in
/// speed, lateral `s * dh/dt`.
pub fn total_accel(start: State, traj: &[State], dt: f64, until: Option<usize>) -> f64 {
    let end = until.map(|u| (u + 1).min(traj.len())).unwrap_or(traj.len());
    if end == 0 {
        return 0.0;
    }
    let mut prev = start;
    let mut acc = 0.0;
    for s in &traj[..end] {
        let lon = (s[3] - prev[3]) / dt;
        let lat = s[3] * wrap_angle(s[2] - prev[2]) / dt;
        acc += lon.hypot(lat);
        prev = *s;
    }
    acc / end as f64
}

/// Relative speed `|v_a - v_b|` of two states (velocity vectors from heading and speed).
pub fn relative_speed(a: State, b: State) -> f64 {
    let va = [a[3] * a[2].cos(), a[3] * a[2].sin()];
    let vb = [b[3] * b[2].cos(), b[3] * b[2].sin()];
    (va[0] - vb[0]).hypot(va[1] - vb[1])
}

/// Mean position error (m) and heading error (degrees) between two trajectories, up to `until`.
pub fn match_errors(a: &[State], b: &[State], until: Option<usize>) -> (f64, f64) {
    let end = until.map(|u| (u + 1).min(a.len())).unwrap_or(a.len()).max(1);
    let (mut p, mut h) = (0.0, 0.0);
    for (x, y) in a[..end].iter().zip(&b[..end]) {
        p += (x[0] - y[0]).hypot(x[1] - y[1]);
        h += wrap_angle(x[2] - y[2]).abs().to_degrees();
    }
    (p / end as f64, h / end as f64)
}

/// A future trajectory in its own frame at `start` (positions only), for nearest-neighbour
/// comparisons.
pub fn local_positions(start: State, traj: &[State]) -> Vec<[f64; 2]> {
    let (c, s) = (start[2].cos(), start[2].sin());
    traj.iter()
        .map(|p| {
            let (dx, dy) = (p[0] - start[0], p[1] - start[1]);
            [c * dx + s * dy, -s * dx + c * dy]
        })
        .collect()
}

/// Smallest mean distance (m) from `q` to any of `bank` (all in local frames, same length).
pub fn nearest_neighbour(q: &[[f64; 2]], bank: &[Vec<[f64; 2]>]) -> f64 {
    bank.iter()
        .map(|b| {
            q.iter().zip(b).map(|(x, y)| (x[0] - y[0]).hypot(x[1] - y[1])).sum::<f64>()
                / q.len().max(1) as f64
        })
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metrics_on_hand_made_trajectories() {
        let start = [0.0, 0.0, 0.0, 10.0];
        // braking 2 m/s^2 at dt 0.5: speed drops 1 m/s per frame
        let traj: Vec<State> =
            (1..=4).map(|k| [k as f64 * 5.0, 0.0, 0.0, 10.0 - k as f64]).collect();
        assert!((forward_accel(start, &traj, 0.5, None) - 2.0).abs() < 1e-12);
        assert!((forward_accel(start, &traj, 0.5, Some(1)) - 2.0).abs() < 1e-12);
        // turning at constant speed: lateral acceleration s * omega
        let turn: Vec<State> = (1..=4).map(|k| [0.0, 0.0, 0.1 * k as f64, 10.0]).collect();
        assert!((total_accel(start, &turn, 0.5, None) - 2.0).abs() < 1e-9);
        assert!(
            (relative_speed([0.0, 0.0, 0.0, 10.0], [0.0, 0.0, std::f64::consts::PI, 5.0]) - 15.0)
                .abs()
                < 1e-9
        );
        let (p, h) = match_errors(&traj, &turn, Some(0));
        assert!((p - 5.0).abs() < 1e-12 && (h - 0.1f64.to_degrees()).abs() < 1e-9);
        let loc = local_positions(
            [10.0, 0.0, std::f64::consts::FRAC_PI_2, 1.0],
            &[[10.0, 3.0, 0.0, 0.0]],
        );
        assert!((loc[0][0] - 3.0).abs() < 1e-12 && loc[0][1].abs() < 1e-12);
        assert!(
            (nearest_neighbour(&[[0.0, 0.0]], &[vec![[3.0, 4.0]], vec![[1.0, 0.0]]]) - 1.0).abs()
                < 1e-12
        );
    }
}
