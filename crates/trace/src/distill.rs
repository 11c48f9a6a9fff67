//! Few-step TRACE by distillation (progressive distillation, Salimans & Ho 2022): a student
//! learns to take in one deterministic DDIM step what its teacher takes in `r` DDIM steps.
//!
//! The teacher samples on `T` steps evenly spread over the schedule's `0..K`, the student on
//! `S` of them, every `r = (T - 1) / (S - 1)`-th (so `S - 1` must divide `T - 1`). A training
//! item noises a real future to the student's level `i`, runs the teacher's `r` DDIM steps
//! down to the student's level `i - 1`, and asks the student for the clean trajectory whose
//! single DDIM step lands exactly there ([`Schedule::ddim_x0_target`]); at the last level
//! (`i = 0`) the target is the teacher's own clean prediction. The loss is TRACE's: squared
//! error of the normalized actions and of the states they roll out to.
//!
//! Guidance is not distilled: it stays a perturbation of the student's clean prediction at
//! each of its steps, exactly as for the teacher ([`crate::sample`]). Distil in rounds
//! (`T = 2S - 1` each) from the trained model down to 2-4 steps.
//!
//! The student starts from the teacher's weights; its checkpoint's config records
//! `diffusion.sampler = "ddim"` and `diffusion.sample_steps = S`, so every command samples it
//! as it was trained.

use std::path::{Path, PathBuf};

use motionkit_core::backend::{Device, Tensor, scalar, with_seed};
use motionkit_core::diffusion::Schedule;
use motionkit_core::progress::Progress;
use motionkit_core::rng::{NormalTensor, Rng};
use motionkit_core::train::runner::{self, Metric, Run, RunOptions, TrainReport, TrainTask};
use motionkit_data::Scene;
use serde::{Deserialize, Serialize};

use crate::config::{Sampler, TraceConfig};
use crate::dynamics::unicycle_states;
use crate::features::{Cond, SampleRef, Target, training_refs};
use crate::model::{TraceModel, norm_actions, norm_states, unnorm_actions};
use crate::train::{draw_batch, load_data, trajectory_loss, validation_batch};

/// What a distillation run does; stored with the run so that `--resume` continues it exactly.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DistillOptions {
    pub run: RunOptions,
    /// The teacher checkpoint directory.
    pub teacher: PathBuf,
    /// The teacher's steps `T` (a distilled teacher's own count is used when it has one).
    pub teacher_steps: usize,
    /// The student's steps `S`.
    pub student_steps: usize,
    pub limit_scenes: Option<usize>,
}

impl runner::TrainOptions for DistillOptions {
    fn run(&self) -> &RunOptions {
        &self.run
    }
    fn run_mut(&mut self) -> &mut RunOptions {
        &mut self.run
    }
}

/// The teacher's and the student's step grids (original steps of the schedule, increasing).
#[derive(Clone, Debug, PartialEq)]
pub struct Grids {
    pub teacher: Vec<usize>,
    pub student: Vec<usize>,
    /// Teacher steps per student step.
    pub ratio: usize,
}

impl Grids {
    /// `Err` unless `1 <= S < T <= K` and `S - 1` divides `T - 1` (or `S = 1`).
    pub fn new(schedule_steps: usize, teacher: usize, student: usize) -> Result<Grids, String> {
        if student == 0 || student >= teacher || teacher > schedule_steps {
            return Err(format!(
                "need 1 <= student steps ({student}) < teacher steps ({teacher}) <= the schedule's {schedule_steps}"
            ));
        }
        let full = Schedule::cosine_default(schedule_steps);
        let t = full.even_steps(teacher);
        if t.len() != teacher {
            return Err(format!("{teacher} steps do not fit evenly in {schedule_steps}"));
        }
        if student == 1 {
            return Ok(Grids { student: vec![t[teacher - 1]], ratio: teacher, teacher: t });
        }
        if !(teacher - 1).is_multiple_of(student - 1) {
            return Err(format!(
                "student steps - 1 ({}) must divide teacher steps - 1 ({}), e.g. --teacher-steps {}",
                student - 1,
                teacher - 1,
                2 * student - 1
            ));
        }
        let ratio = (teacher - 1) / (student - 1);
        let s = (0..student).map(|i| t[i * ratio]).collect();
        Ok(Grids { teacher: t, student: s, ratio })
    }

    /// The teacher grid index of student level `i`.
    fn teacher_index(&self, i: usize) -> usize {
        if self.student.len() == 1 { self.teacher.len() - 1 } else { i * self.ratio }
    }
}

/// The noise schedules of a distillation: the trained one and its teacher and student
/// respacings (built once per run).
struct Schedules {
    full: Schedule,
    teacher: Schedule,
    student: Schedule,
}

impl Schedules {
    fn new(schedule_steps: usize, grids: &Grids) -> Schedules {
        let full = Schedule::cosine_default(schedule_steps);
        let teacher = full.respaced(&grids.teacher);
        let student = full.respaced(&grids.student);
        Schedules { full, teacher, student }
    }
}

/// The distillation training task.
struct DistillTask<'a> {
    teacher: &'a TraceModel,
    config: &'a TraceConfig,
    grids: Grids,
    schedules: Schedules,
    scenes: &'a [Scene],
    refs: Vec<SampleRef>,
    batch: usize,
    device: Device,
    validation: (Cond, Target),
}

impl DistillTask<'_> {
    /// The clean trajectory `[B, T, 2]` (normalized actions) the student should predict from
    /// `x` at student level `i`.
    fn target(&self, cond: &Cond, x: Tensor<3>, i: usize) -> Tensor<3> {
        let Schedules { teacher, student, .. } = &self.schedules;
        let b = x.dims()[0];
        let ctx = self.teacher.context(cond).detach();
        let top = self.grids.teacher_index(i);
        // the teacher's steps from level `top` down to just above `bottom` (the student's
        // next level); from the lowest student level the chain runs out to the clean end
        let bottom = if i == 0 { None } else { Some(self.grids.teacher_index(i - 1)) };
        let mut y = x.clone().detach();
        for j in (bottom.map_or(0, |l| l + 1)..=top).rev() {
            let k = vec![self.grids.teacher[j]; b];
            let x0 = self.teacher.forward(y.clone(), &k, &ctx, self.config).detach();
            y = teacher.ddim_step(x0, y, &vec![j; b]).detach();
        }
        match bottom {
            None => y, // DDIM's step from the lowest level is the clean prediction itself
            Some(_) => student.ddim_x0_target(x, y, &vec![i; b]).detach(),
        }
    }

    /// TRACE's loss of the student's prediction at level `i` against the distillation target.
    fn loss(
        &self,
        student: &TraceModel,
        cond: &Cond,
        target: &Target,
        i: usize,
        rng: &mut Rng,
    ) -> Tensor<1> {
        let features = &self.config.features;
        let b = cond.cur.dims()[0];
        let k = self.grids.student[i];
        let x0_data = norm_actions(target.actions.clone(), features);
        let noise = rng.normal_tensor([b, features.horizon, 2], &cond.cur.device());
        let x = self.schedules.full.q_sample(x0_data, &vec![k; b], noise);
        let wanted = self.target(cond, x.clone(), i);
        let predicted = student.forward(x, &vec![k; b], &student.context(cond), self.config);
        let wanted_states = norm_states(
            unicycle_states(cond.cur.clone(), unnorm_actions(wanted.clone(), features), features),
            features,
        );
        trajectory_loss(predicted, wanted, wanted_states, cond, features)
    }
}

impl TrainTask for DistillTask<'_> {
    type Model = TraceModel;
    fn batch_loss(
        &self,
        model: &TraceModel,
        _step: usize,
        rng: &mut Rng,
    ) -> crate::Result<Tensor<1>> {
        let (cond, target) = draw_batch(
            self.scenes,
            &self.refs,
            self.batch,
            (&self.config.features, &self.config.dropout),
            &self.device,
            rng,
        );
        let i = rng.int(0, self.grids.student.len() as i64 - 1) as usize;
        Ok(self.loss(model, &cond, &target, i, rng))
    }
    fn validate(
        &self,
        model: &TraceModel,
        _step: usize,
        rng: &mut Rng,
    ) -> crate::Result<Vec<Metric>> {
        let (cond, target) = &self.validation;
        let levels = self.grids.student.len();
        let total: f64 = (0..levels).map(|i| scalar(self.loss(model, cond, target, i, rng))).sum();
        Ok(vec![Metric::new("val_loss", total / levels as f64)])
    }
}

/// Distil (or, with `resume`, continue distilling) the teacher of `options` into a student
/// checkpoint in `out`.
pub fn distill(
    data: &[PathBuf],
    options: DistillOptions,
    out: &Path,
    resume: bool,
    device: &Device,
    progress: &mut dyn Progress,
) -> crate::Result<TrainReport<DistillOptions>> {
    let names = data.iter().map(|p| motionkit_base::assets::shown(p)).collect();
    let run = Run::open(out, resume, options, names)?;
    let opts = run.options().clone();
    let (teacher, teacher_config) = crate::load_model(&opts.teacher, device)?;
    let teacher_steps = teacher_config.diffusion.sample_steps.unwrap_or(opts.teacher_steps);
    let grids = Grids::new(teacher_config.diffusion.steps, teacher_steps, opts.student_steps)
        .map_err(|m| crate::Error::invalid("--steps/--teacher-steps", m))?;
    let mut config = teacher_config.clone();
    config.diffusion.sampler = Sampler::Ddim;
    config.diffusion.sample_steps = Some(opts.student_steps);
    // the student learns the teacher's predictions; no term of the teacher's own loss
    config.loss = crate::config::LossConfig::default();
    let scenes = load_data(data, opts.limit_scenes)?;
    let refs = training_refs(&scenes.train, &config.features, 1);
    if refs.is_empty() {
        return Err(crate::Error::invalid(format!("{data:?}"), "no training samples"));
    }
    let autodiff = device.clone().autodiff();
    let task = DistillTask {
        teacher: &teacher,
        config: &config,
        schedules: Schedules::new(config.diffusion.steps, &grids),
        grids,
        scenes: &scenes.train,
        refs,
        batch: opts.run.batch,
        device: autodiff.clone(),
        validation: validation_batch(data, &scenes.val, &config.features, device)?,
    };
    // the student starts as a copy of the teacher
    let student = with_seed(&autodiff, opts.run.seed, || TraceModel::new(&config, &autodiff));
    let student = motionkit_core::checkpoint::load_weights(&opts.teacher, student)?;
    run.train(&task, &config, student, progress)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grids_nest_the_student_in_the_teacher() {
        let g = Grids::new(100, 7, 4).unwrap();
        assert_eq!(g.teacher, vec![0, 17, 33, 50, 66, 83, 99]);
        assert_eq!((g.student.clone(), g.ratio), (vec![0, 33, 66, 99], 2));
        assert_eq!(g.teacher_index(3), 6);
        let one = Grids::new(100, 3, 1).unwrap();
        assert_eq!(one.student, vec![99]);
        assert!(Grids::new(100, 8, 4).unwrap_err().contains("--teacher-steps 7"));
        assert!(Grids::new(100, 4, 4).is_err() && Grids::new(20, 40, 4).is_err());
    }
}
