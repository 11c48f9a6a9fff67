//! Guidance losses on world-frame trajectories of a whole scene (waypoint, obstacle, agent
//! collision, social group, target speed) and their parsing from CLI/TOML specs.

use motionkit_core::backend::{Device, Tensor, tensor};
use motionkit_core::nn::bilinear_query;
use motionkit_geometry::{Grid, P2};
use serde::{Deserialize, Serialize};

/// One weighted guidance objective.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GuideTerm {
    pub kind: GuideKind,
    pub weight: f64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase", tag = "name")]
pub enum GuideKind {
    /// Pass through the agent's goal at any time: `sum_t softmin_t(d / 0.25 m) d_t^2`.
    Waypoint,
    /// Keep the agent's disk out of map obstacles (signed-distance penetration).
    Obstacle,
    /// Keep agents' disks apart (scene level: all agents denoised jointly).
    Agent,
    /// Walk with the nearest member of the agent's group at about 1.5 m (scene level).
    Social,
    /// Hold a target speed (m/s).
    Speed { target: f64 },
}

impl GuideKind {
    pub fn name(&self) -> &'static str {
        match self {
            Self::Waypoint => "waypoint",
            Self::Obstacle => "obstacle",
            Self::Agent => "agent",
            Self::Social => "social",
            Self::Speed { .. } => "speed",
        }
    }
    /// Terms coupling agents: filtering must choose one sample index for the whole scene.
    pub fn scene_level(&self) -> bool {
        matches!(self, Self::Agent | Self::Social)
    }
    /// Default weights: a sweep over 1/10/100 (0.1/1/10 for waypoint) on 8 ORCA-Maps test scenes
    /// with the small model found 1 enough for each term with clean guidance (lower guidance error
    /// at larger weights came with worse realism EMD or overshoot).
    pub fn default_weight(&self) -> f64 {
        1.0
    }
}

/// Parse `name[:weight][,name[:weight]...]` (speed takes `speed=TARGET[:weight]`), or `none`.
pub fn parse_spec(spec: &str) -> crate::Result<Vec<GuideTerm>> {
    let mut v = Vec::new();
    for part in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
        if part == "none" {
            continue;
        }
        let (head, weight) = match part.split_once(':') {
            Some((h, w)) => (
                h,
                Some(w.parse::<f64>().map_err(|_| {
                    crate::Error::invalid(
                        "--guide",
                        format!("weight '{w}' of '{h}' is not a number"),
                    )
                })?),
            ),
            None => (part, None),
        };
        let kind = match head.split_once('=') {
            Some(("speed", t)) => GuideKind::Speed {
                target: t.parse().map_err(|_| {
                    crate::Error::invalid("--guide", format!("speed target '{t}' is not a number"))
                })?,
            },
            None if head == "waypoint" => GuideKind::Waypoint,
            None if head == "obstacle" => GuideKind::Obstacle,
            None if head == "agent" => GuideKind::Agent,
            None if head == "social" => GuideKind::Social,
            _ => {
                return Err(crate::Error::invalid(
                    "--guide",
                    format!(
                        "unknown guidance '{head}', expected waypoint, obstacle, agent, social or speed=TARGET"
                    ),
                ));
            }
        };
        let weight = weight.unwrap_or_else(|| kind.default_weight());
        if !weight.is_finite() || weight < 0.0 {
            return Err(crate::Error::invalid(
                "--guide",
                format!("weight of '{head}' must be a non-negative number"),
            ));
        }
        v.push(GuideTerm { kind, weight });
    }
    Ok(v)
}

/// Read guidance terms from a TOML file: `[[guide]] name = "waypoint" weight = 1.0`.
pub fn load_spec_file(path: &std::path::Path) -> crate::Result<Vec<GuideTerm>> {
    #[derive(Deserialize)]
    struct F {
        guide: Vec<GuideTerm>,
    }
    let text = std::fs::read_to_string(path)
        .map_err(|e| crate::Error::io(path, "read guidance file", e))?;
    let f: F = toml::from_str(&text).map_err(|e| {
        crate::Error::invalid(path.display(), format!("invalid guidance file: {}", e.message()))
    })?;
    Ok(f.guide)
}

/// What the losses need to know about the scene being sampled. Rows of the batch are
/// agent-major: row `a * samples + s` is sample `s` of agent `a`.
pub struct SceneGuide {
    pub agents: usize,
    pub samples: usize,
    pub radius: Vec<f64>,
    /// Goal per agent (waypoint guidance).
    pub goals: Option<Vec<P2>>,
    /// Signed distance to obstacles `[1, 1, H, W]` on `grid` (obstacle guidance).
    pub sdf: Option<(Tensor<4>, Grid)>,
    /// Per agent: (neighbour index in the group, whether this agent leads and is not guided).
    pub social: Option<Vec<Option<(usize, bool)>>>,
    pub device: Device,
}

/// Margin kept from obstacles and buffer between agents (m), as in the reference losses.
pub const OBSTACLE_MARGIN: f64 = 0.1;
pub const AGENT_BUFFER: f64 = 0.2;
pub const SOCIAL_DIST: f64 = 1.5;
/// Temperature (m) of the soft minimum over time in the waypoint loss.
pub const WAYPOINT_TEMPERATURE: f64 = 0.25;

impl SceneGuide {
    /// Loss of one term per (agent, sample): `[A, S]`. `pos` is `[A, S, T, 2]` (world), `speed`
    /// `[A, S, T]`.
    pub fn term(&self, kind: &GuideKind, pos: &Tensor<4>, speed: &Tensor<3>) -> Tensor<2> {
        let (a, s) = (self.agents, self.samples);
        let t = pos.dims()[2];
        let dev = &self.device;
        match kind {
            GuideKind::Waypoint => {
                let goals = self.goals.as_ref().expect("waypoint guidance needs goals");
                let g = tensor(
                    goals.iter().flat_map(|p| [p[0] as f32, p[1] as f32]).collect(),
                    [a, 1, 1, 2],
                    dev,
                );
                let d2 = (pos.clone() - g).powi_scalar(2).sum_dim(3).reshape([a, s, t]);
                let d = (d2.clone() + 1e-6).sqrt();
                let w = burn::tensor::activation::softmin(d / WAYPOINT_TEMPERATURE, 2);
                (w * d2).sum_dim(2).reshape([a, s])
            }
            GuideKind::Obstacle => {
                let (sdf, grid) = self.sdf.as_ref().expect("obstacle guidance needs a map");
                let top = grid.origin[1] + grid.height as f64 * grid.res;
                let flat = pos.clone().reshape([1, a * s * t, 2]);
                let sx = 2.0 / (grid.res * grid.width as f64);
                let sy = 2.0 / (grid.res * grid.height as f64);
                let u = (flat.clone().narrow(2, 0, 1) - grid.origin[0]) * sx - 1.0;
                let v = (flat.narrow(2, 1, 1).neg() + top) * sy - 1.0;
                let q = bilinear_query(sdf.clone(), Tensor::cat(vec![u, v], 2)).reshape([a, s, t]);
                let r = tensor(
                    self.radius.iter().map(|&r| (r + OBSTACLE_MARGIN) as f32).collect(),
                    [a, 1, 1],
                    dev,
                );
                (r - q).clamp_min(0.0).sum_dim(2).reshape([a, s])
            }
            GuideKind::Agent => {
                if a < 2 {
                    return Tensor::zeros([a, s], dev);
                }
                let pi = pos.clone().reshape([a, 1, s, t, 2]);
                let pj = pos.clone().reshape([1, a, s, t, 2]);
                let d = ((pi - pj).powi_scalar(2).sum_dim(4) + 1e-6).sqrt().reshape([a, a, s, t]);
                let mut rr = vec![0f32; a * a];
                for i in 0..a {
                    for j in 0..a {
                        rr[i * a + j] = if i == j {
                            0.0
                        } else {
                            (self.radius[i] + self.radius[j] + AGENT_BUFFER) as f32
                        };
                    }
                }
                let rsum = tensor(rr.clone(), [a, a, 1, 1], dev);
                let mask = tensor(
                    rr.iter().map(|&v| if v > 0.0 { 1.0 } else { 0.0 }).collect(),
                    [a, a, 1, 1],
                    dev,
                );
                let pen = ((d / (rsum + 1e-6)).neg() + 1.0).clamp_min(0.0) * mask;
                pen.sum_dim(3).sum_dim(1).reshape([a, s])
            }
            GuideKind::Social => {
                let Some(soc) = &self.social else { return Tensor::zeros([a, s], dev) };
                let mut rows = Vec::new();
                for (i, m) in soc.iter().enumerate() {
                    match m {
                        Some((j, false)) => {
                            let pi = pos.clone().narrow(0, i, 1);
                            let pj = pos.clone().narrow(0, *j, 1).detach();
                            let d = ((pi - pj).powi_scalar(2).sum_dim(3) + 1e-6).sqrt();
                            rows.push((d - SOCIAL_DIST).powi_scalar(2).mean_dim(2).reshape([1, s]));
                        }
                        _ => rows.push(Tensor::zeros([1, s], dev)),
                    }
                }
                Tensor::cat(rows, 0)
            }
            GuideKind::Speed { target } => {
                (speed.clone() - *target).powi_scalar(2).mean_dim(2).reshape([a, s])
            }
        }
    }

    /// The coupling terms' loss (agent avoidance, social groups; weighted) on agent `i` taking
    /// sample `si` from agent `j` taking sample `sj`, on host positions `world[A][S][T]`: the
    /// penalties of [`Self::term`] between two chosen samples. Summed over `j` with every
    /// agent at one index `si`, it is those terms' part of `term`'s `[i, si]`.
    pub fn coupling(
        &self,
        terms: &[GuideTerm],
        world: &[Vec<Vec<P2>>],
        (i, si): (usize, usize),
        (j, sj): (usize, usize),
    ) -> f64 {
        if i == j {
            return 0.0;
        }
        let (pi, pj) = (&world[i][si], &world[j][sj]);
        let dist = pi
            .iter()
            .zip(pj)
            .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + 1e-6).sqrt());
        let mut cost = 0.0;
        for term in terms {
            match term.kind {
                GuideKind::Agent => {
                    let r = self.radius[i] + self.radius[j] + AGENT_BUFFER + 1e-6;
                    let pen: f64 = dist.clone().map(|d| (1.0 - d / r).max(0.0)).sum();
                    cost += term.weight * pen;
                }
                GuideKind::Social => {
                    let partner = self.social.as_ref().and_then(|s| s[i]);
                    if partner == Some((j, false)) {
                        let n = pi.len().max(1) as f64;
                        let pen: f64 = dist.clone().map(|d| (d - SOCIAL_DIST).powi(2)).sum();
                        cost += term.weight * pen / n;
                    }
                }
                _ => {}
            }
        }
        cost
    }

    /// Weighted sum of terms per (agent, sample) `[A, S]`, and the scalar guidance objective:
    /// its sum over rows, so that the gradient each trajectory receives does not depend on how
    /// many agents and samples share the batch (the reference averages, which does).
    pub fn total(
        &self,
        terms: &[GuideTerm],
        pos: &Tensor<4>,
        speed: &Tensor<3>,
    ) -> (Tensor<2>, Tensor<1>) {
        let mut per = Tensor::zeros([self.agents, self.samples], &self.device);
        for t in terms {
            per = per + self.term(&t.kind, pos, speed) * t.weight;
        }
        let obj = per.clone().sum();
        (per, obj)
    }
}

/// Social groups at the current frame: connected components of agents within `dist` m whose
/// headings differ by less than 45 degrees. Returns, per agent, its nearest group member and
/// whether it leads (the first member of its group, which is left unguided).
pub fn social_groups(pos: &[P2], heading: &[f64], dist: f64) -> Vec<Option<(usize, bool)>> {
    let n = pos.len();
    let close = |i: usize, j: usize| {
        let d = ((pos[i][0] - pos[j][0]).powi(2) + (pos[i][1] - pos[j][1]).powi(2)).sqrt();
        d < dist
            && motionkit_geometry::wrap_angle(heading[i] - heading[j]).abs()
                < std::f64::consts::FRAC_PI_4
    };
    let mut comp = vec![usize::MAX; n];
    for s in 0..n {
        if comp[s] != usize::MAX {
            continue;
        }
        comp[s] = s;
        let mut stack = vec![s];
        while let Some(i) = stack.pop() {
            for j in 0..n {
                if comp[j] == usize::MAX && close(i, j) {
                    comp[j] = s;
                    stack.push(j);
                }
            }
        }
    }
    (0..n)
        .map(|i| {
            let members: Vec<usize> = (0..n).filter(|&j| j != i && comp[j] == comp[i]).collect();
            let nearest = members.iter().copied().min_by(|&x, &y| {
                let dx = (pos[i][0] - pos[x][0]).powi(2) + (pos[i][1] - pos[x][1]).powi(2);
                let dy = (pos[i][0] - pos[y][0]).powi(2) + (pos[i][1] - pos[y][1]).powi(2);
                dx.total_cmp(&dy)
            })?;
            Some((nearest, comp[i] == i))
        })
        .collect()
}
