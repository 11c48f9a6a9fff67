//! The Bicycle baseline of Table 4.2 (in the spirit of AdvSim): one pre-chosen adversary's
//! control profile (acceleration and steering rate per step) is optimized directly through the
//! kinematic bicycle model, without the learned traffic model, under collision penalties with
//! the other (recorded) vehicles and the map and an acceleration regularizer. Open-loop
//! planners give exact gradients; a closed-loop planner is re-rolled for central finite
//! differences of every control (two rollouts per parameter per iteration).
//!
//! The adversary is the vehicle that passes the feasibility test and comes closest to the
//! planner's initial rollout. For usefulness and plausibility the finished scenario is then
//! fitted with the traffic model (its NLL) and given to the same solution optimization as STRIVE.

use motionkit_core::backend::{Device, Tensor, tensor, to_vec};
use motionkit_core::progress::Progress;
use motionkit_core::rng::Rng;
use motionkit_data::traffic::TrafficScene;

use crate::attack::{Adam, AttackConfig, Job, Scenario, Setup, attack_mask, collision_of, episode, feasible, fit, roll_planners, solution_ok, solve};
use crate::batch::Batch;
use crate::bicycle::{BikeTensor, rollout};
use crate::collision::{upsample, vehicle_penalty};
use crate::planner::{Planner, State};

/// Weight of the acceleration regularizer (mean squared control).
pub const W_ACCEL: f64 = 0.1;
/// Finite-difference step for closed-loop planners.
pub const FD_STEP: f64 = 0.05;

struct Problem {
    b: usize,
    n: usize,
    t: usize,
    adv: Vec<usize>,
    /// `[B, N, T, 4]` others' recorded futures (scene frame) as `(x, y, cos, sin)`.
    others: Vec<f32>,
    /// `[B, N, 1, 1]` one-hot adversary slot.
    onehot: Vec<f32>,
    init: [Vec<f32>; 5],
    length: Vec<f32>,
}

impl Problem {
    fn loss(&self, controls: Tensor<3>, plan: &[Vec<State>], bt: &Batch, acfg: &AttackConfig, dev: &Device) -> Tensor<1> {
        let (b, n, t) = (self.b, self.n, self.t);
        let t1 = |v: &Vec<f32>| tensor(v.clone(), [b], dev);
        let init = BikeTensor { x: t1(&self.init[0]), y: t1(&self.init[1]), h: t1(&self.init[2]), s: t1(&self.init[3]), k: t1(&self.init[4]) };
        let st = rollout(&init, controls.clone(), &t1(&self.length), bt.dt); // [B, T, 4]
        let pos = st.clone().narrow(2, 0, 2);
        let h = st.narrow(2, 2, 1);
        let adv = Tensor::cat(vec![pos.clone(), h.clone().cos(), h.sin()], 2).reshape([b, 1, t, 4]);
        let oh = tensor(self.onehot.clone(), [b, n, 1, 1], dev);
        let others = tensor(self.others.clone(), [b, n, t, 4], dev);
        let full = others * (-oh.clone() + 1.0) + adv * oh.clone();
        // adversary-to-planner distance, softmin weights on the host values
        let mut plan_v = vec![];
        for p in plan.iter().take(b) {
            for s in p {
                plan_v.extend_from_slice(&[s[0] as f32, s[1] as f32]);
            }
        }
        let plan_t = tensor(plan_v.clone(), [b, t, 2], dev);
        let d2 = (pos - plan_t).powi_scalar(2).sum_dim(2).reshape([b, t]);
        let dh = to_vec(d2.clone());
        let mut w = vec![0.0f32; b * t];
        for bi in 0..b {
            let d: Vec<f64> = (0..t).map(|k| (dh[bi * t + k] as f64).sqrt()).collect();
            let m = d.iter().copied().fold(f64::INFINITY, f64::min);
            let z: f64 = d.iter().map(|x| (-(x - m)).exp()).sum();
            for k in 0..t {
                w[bi * t + k] = ((-(d[k] - m)).exp() / z) as f32;
            }
        }
        let l_adv = (d2 * tensor(w, [b, t], dev)).sum_dim(1).reshape([b]) * acfg.w_adv;
        // collisions of the adversary with the other non-ego vehicles, on 3x upsampled futures
        let mut pairs = vec![0.0f32; b * n * n];
        for bi in 0..b {
            let a = self.adv[bi];
            for j in 1..n {
                if j != a && bt.is_valid(bi, j) {
                    pairs[(bi * n + a) * n + j] = 1.0;
                    pairs[(bi * n + j) * n + a] = 1.0;
                }
            }
        }
        let up = upsample(full.clone(), 3);
        let dir = up.clone().narrow(3, 2, 2);
        let dir = dir.clone() / (dir.powi_scalar(2).sum_dim(3) + 1e-9).sqrt();
        let nv = tensor(bt.valid.chunks(n).map(|c| c.iter().sum::<f32>()).collect(), [b], dev);
        let l_coll = vehicle_penalty(up.narrow(3, 0, 2), dir, tensor(bt.lw.clone(), [b, n, 2], dev), tensor(pairs, [b, n, n], dev), nv, acfg.coll_buffer) * acfg.w_coll;
        let inp_lw = tensor(bt.lw.clone(), [b, n, 2], dev);
        let host = to_vec(full.clone());
        let maps: Vec<&motionkit_data::roadnet::MapRaster> = bt.maps.iter().map(|m| &m.raster).collect();
        let tg = crate::collision::env_targets(&host, [b, n, t], &bt.frames, &maps, &bt.lw, &bt.valid);
        let env = crate::collision::env_penalty(full.narrow(3, 0, 2), inp_lw, &tg, dev); // [B, N]
        let l_env = (env * oh.reshape([b, n])).sum_dim(1).reshape([b]) * acfg.w_env;
        let l_acc = controls.powi_scalar(2).mean_dim(2).mean_dim(1).reshape([b]) * W_ACCEL;
        (l_adv + l_coll + l_env + l_acc).sum()
    }

    fn adversary_states(&self, controls: &[f32], dt: f64, dev: &Device) -> Vec<Vec<State>> {
        let (b, t) = (self.b, self.t);
        let t1 = |v: &Vec<f32>| tensor(v.clone(), [b], dev);
        let init = BikeTensor { x: t1(&self.init[0]), y: t1(&self.init[1]), h: t1(&self.init[2]), s: t1(&self.init[3]), k: t1(&self.init[4]) };
        let st = to_vec(rollout(&init, tensor(controls.to_vec(), [b, t, 2], dev), &t1(&self.length), dt));
        (0..b).map(|bi| (0..t).map(|k| {
            let o = (bi * t + k) * 4;
            [st[o] as f64, st[o + 1] as f64, st[o + 2] as f64, st[o + 3] as f64]
        }).collect()).collect()
    }
}

/// Run the Bicycle baseline on one batch of scenes.
pub fn bicycle_batch(job: Job, scenes: &[&TrafficScene], seed: u64, progress: &mut dyn Progress) -> crate::Result<Vec<Scenario>> {
    let Job { model, cfg, acfg, ds, spec, device } = job;
    let t0 = std::time::Instant::now();
    let dev = device.clone().autodiff();
    let batch = Batch::new(scenes, ds, cfg)?;
    let setup = Setup::new(model, cfg, batch, &dev);
    let bt = &setup.batch;
    let (b, n, t, l) = (bt.b, bt.n, bt.future, cfg.latent);
    let mut rng = Rng::derive(seed, 4242);
    let mut planners: Vec<Box<dyn Planner>> = (0..b).map(|_| spec.build()).collect();
    let closed = planners[0].closed_loop();
    let feas = feasible(&setup, &mut rng, acfg.feasibility_samples, acfg.feasibility_radius);
    let recorded = bt.future_states.clone();
    let eps = (0..b).map(|bi| feas[bi].then(|| episode(&setup, scenes, ds, bi, &recorded[bi]))).collect();
    let plan0 = roll_planners(&mut planners, eps, &setup);
    let mut status: Vec<Option<(String, Option<String>)>> = (0..b)
        .map(|bi| match (&plan0[bi], feas[bi]) {
            (_, false) => Some(("filtered".to_string(), Some("no moving vehicle in front comes within 10 m of the ego in 20 prior samples".to_string()))),
            (Some(Err(e)), _) => Some(("failed".to_string(), Some(e.clone()))),
            _ => None,
        })
        .collect();
    let mut plan: Vec<Vec<State>> = (0..b).map(|bi| match &plan0[bi] { Some(Ok(p)) => p.clone(), _ => recorded[bi][0].clone() }).collect();
    // pre-chosen adversary: closest approach to the initial planner rollout
    let am = attack_mask(bt);
    let adv: Vec<usize> = (0..b)
        .map(|bi| {
            (1..n)
                .filter(|&i| am[bi * n + i] > 0.0)
                .min_by(|&i, &j| {
                    let d = |a: usize| (0..t).map(|k| (recorded[bi][a][k][0] - plan[bi][k][0]).hypot(recorded[bi][a][k][1] - plan[bi][k][1])).fold(f64::INFINITY, f64::min);
                    d(i).total_cmp(&d(j))
                })
                .unwrap_or(1.min(n - 1))
        })
        .collect();
    for bi in 0..b {
        if status[bi].is_none() && am[bi * n + adv[bi]] == 0.0 {
            status[bi] = Some(("filtered".into(), Some("no vehicle in front of the ego to act as the adversary".into())));
        }
    }
    let mut others = vec![0.0f32; b * n * t * 4];
    let mut onehot = vec![0.0f32; b * n];
    let mut init: [Vec<f32>; 5] = Default::default();
    let mut length = vec![];
    for bi in 0..b {
        for i in 0..n {
            for k in 0..t {
                let s = recorded[bi][i][k];
                let o = ((bi * n + i) * t + k) * 4;
                others[o..o + 4].copy_from_slice(&[s[0] as f32, s[1] as f32, s[2].cos() as f32, s[2].sin() as f32]);
            }
        }
        onehot[bi * n + adv[bi]] = 1.0;
        let s0 = bt.init_state(bi, adv[bi]);
        for (k, v) in [s0.x, s0.y, s0.h, s0.s, s0.k].into_iter().enumerate() {
            init[k].push(v as f32);
        }
        length.push(bt.length(bi, adv[bi]).max(1.0) as f32);
    }
    let prob = Problem { b, n, t, adv: adv.clone(), others, onehot, init, length };
    let mut u = vec![0.0f32; b * t * 2];
    let mut done: Vec<Option<(usize, usize)>> = vec![None; b];
    let mut adam = Adam::new(u.len(), acfg.adv_lr);
    let iters = if closed { acfg.fd_iters } else { acfg.adv_iters_open };
    let mut used = vec![0; b];
    progress.start("bicycle", iters as u64);
    for it in 0..=iters {
        let adv_states = prob.adversary_states(&u, bt.dt, &dev);
        let mut states = recorded.clone();
        for bi in 0..b {
            states[bi][adv[bi]] = adv_states[bi].clone();
        }
        if closed && it > 0 {
            let need: Vec<bool> = (0..b).map(|bi| status[bi].is_none() && done[bi].is_none()).collect();
            let eps = (0..b).map(|bi| need[bi].then(|| episode(&setup, scenes, ds, bi, &states[bi]))).collect();
            for (bi, r) in roll_planners(&mut planners, eps, &setup).into_iter().enumerate() {
                match r {
                    Some(Ok(p)) => plan[bi] = p,
                    Some(Err(e)) => status[bi] = Some(("failed".into(), Some(e))),
                    None => {}
                }
            }
        }
        for bi in 0..b {
            if status[bi].is_none() && done[bi].is_none() {
                used[bi] = it;
                if let Some(c) = collision_of(&setup, bi, &plan[bi], &states[bi]) {
                    done[bi] = Some(c);
                }
            }
        }
        let active: Vec<bool> = (0..b).map(|bi| status[bi].is_none() && done[bi].is_none()).collect();
        if it == iters || !active.iter().any(|&a| a) {
            break;
        }
        let mask: Vec<f32> = (0..b * t * 2).map(|k| if active[k / (t * 2)] { 1.0 } else { 0.0 }).collect();
        let g = if !closed {
            let ut = tensor(u.clone(), [b, t, 2], &dev).require_grad();
            let loss = prob.loss(ut.clone(), &plan, bt, acfg, &dev);
            to_vec(ut.grad(&loss.backward()).expect("controls have a gradient"))
        } else {
            // central differences through the closed-loop planner
            let base = device.clone();
            let mut g = vec![0.0f32; u.len()];
            for k in 0..t * 2 {
                let mut vals = [0.0f64; 2];
                for (si, sign) in [1.0f32, -1.0].iter().enumerate() {
                    let mut up = u.clone();
                    for bi in 0..b {
                        up[bi * t * 2 + k] += sign * FD_STEP as f32;
                    }
                    let adv_states = prob.adversary_states(&up, bt.dt, &base);
                    let mut st = recorded.clone();
                    for bi in 0..b {
                        st[bi][adv[bi]] = adv_states[bi].clone();
                    }
                    let eps = (0..b).map(|bi| active[bi].then(|| episode(&setup, scenes, ds, bi, &st[bi]))).collect();
                    let mut pl = plan.clone();
                    for (bi, r) in roll_planners(&mut planners, eps, &setup).into_iter().enumerate() {
                        if let Some(Ok(p)) = r {
                            pl[bi] = p;
                        }
                    }
                    vals[si] = motionkit_core::backend::scalar(prob.loss(tensor(up, [b, t, 2], &base), &pl, bt, acfg, &base));
                }
                // the loss is a sum over scenes and control k moves every scene's: each scene's
                // own term dominates its derivative, which is what the batch shares
                let d = ((vals[0] - vals[1]) / (2.0 * FD_STEP)) as f32;
                for bi in 0..b {
                    g[bi * t * 2 + k] = d;
                }
            }
            g
        };
        adam.step(&mut u, &g, &mask);
        progress.inc(1);
    }
    progress.finish();
    // final scenario futures (scene frame)
    let adv_states = prob.adversary_states(&u, bt.dt, &dev);
    let mut states = recorded.clone();
    for bi in 0..b {
        states[bi][adv[bi]] = adv_states[bi].clone();
        states[bi][0] = plan[bi].clone();
    }
    // fit the traffic model to the generated scenario (NLL, and the solution's starting point)
    let mut z = setup.post_mean_host.clone();
    let rows: Vec<f32> = (0..b * n).map(|r| if done[r / n].is_some() { bt.valid[r] } else { 0.0 }).collect();
    fit(&setup, &mut z, &states, &rows, acfg.init_iters, acfg.init_lr, acfg.w_match, 0.0);
    let nll = to_vec(setup.prior_nll(&tensor(z.clone(), [b * n, l], &dev)));
    let colliding: Vec<bool> = done.iter().map(|d| d.is_some()).collect();
    let (z_sol, sol_states) = solve(&setup, acfg, &z, &states, &colliding, progress);
    let secs = t0.elapsed().as_secs_f64() / b as f64;
    let mut out = vec![];
    for bi in 0..b {
        let sc = scenes[bi];
        let slots: Vec<usize> = bt.slots[bi].iter().copied().filter(|&s| s != usize::MAX).collect();
        let nv = slots.len();
        let world = |tr: &Vec<Vec<State>>| -> Vec<Vec<State>> { (0..nv).map(|i| bt.to_world(bi, &tr[i])).collect() };
        let zrows = |zz: &[f32]| -> Vec<Vec<f32>> { (0..nv).map(|i| zz[(bi * n + i) * l..(bi * n + i + 1) * l].to_vec()).collect() };
        let optimized = status[bi].is_none();
        let (st, reason) = match &status[bi] {
            Some((s, r)) => (s.clone(), r.clone()),
            None => (if done[bi].is_some() { "collision".into() } else { "no_collision".into() }, None),
        };
        let mut fut_init = world(&recorded[bi]);
        if let Some(Ok(p)) = &plan0[bi] {
            fut_init[0] = bt.to_world(bi, p);
        }
        let mut sc_out = Scenario::skeleton(sc, bt, bi, spec.name(), (st, reason), fut_init, zrows(&setup.prior_mean_host));
        sc_out.fut_adv = optimized.then(|| world(&states[bi]));
        sc_out.fut_sol = done[bi].map(|_| world(&sol_states[bi]));
        sc_out.attack_agt = done[bi].map(|c| c.0);
        sc_out.attack_t = done[bi].map(|c| c.1);
        sc_out.solution_found = done[bi].map(|_| solution_ok(bt, bi, &sol_states[bi]));
        sc_out.z_adv = done[bi].map(|_| zrows(&z));
        sc_out.z_sol = done[bi].map(|_| zrows(&z_sol));
        sc_out.nll_attacker = done[bi].map(|c| nll[bi * n + c.0] as f64);
        sc_out.adv_iters = used[bi];
        sc_out.seconds = secs;
        out.push(sc_out);
    }
    Ok(out)
}
