//! Observations and their mirrors on retargeted clips: the state mirror is an involution, a
//! mirrored clip (HuMoR's own mirroring of the motion) gives the mirrored features, and the
//! action mirror is an involution that the policy's symmetry loss can rely on.

use std::sync::Arc;

use motionkit_body::BodyModel;
use motionkit_pacer::env::clip_state;
use motionkit_pacer::features::{self, BodyState, SELF_OBS, mirror_state};
use motionkit_pacer::humanoid::{HINGE_COUNT, Humanoid};
use motionkit_pacer::motion;
use motionkit_pacer::sim::{self, Data};

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn obs(s: &BodyState) -> Vec<f32> {
    let mut o = Vec::new();
    features::self_obs(s, &mut o);
    features::amp_frame(s, &mut o);
    o
}

#[test]
fn mirrors_are_involutions_and_a_mirrored_clip_gives_the_mirrored_features() {
    let mj = sim::locate_or_setup().expect("MuJoCo library");
    let model = BodyModel::load(&motionkit_body::model::default_dir()).unwrap();
    let data_dir = motionkit_base::assets::resolve(std::path::Path::new("data/humor-deepmimic"));
    let clips = motion::read_clips(&data_dir, &["0walk_forward".into()]).unwrap();
    let (plain, mirrored) = (&clips[0], &clips[1]);
    assert!(mirrored.name.ends_with("_mirror"), "{}", mirrored.name);
    let h = Humanoid::new(&model, &plain.betas).unwrap();
    let m = Arc::new(mj.load_xml_text(&h.mjcf(1.0 / 120.0)).unwrap());
    let (rp, rm) =
        (motion::retarget(plain, &h, &m).unwrap(), motion::retarget(mirrored, &h, &m).unwrap());
    let mut d = Data::new(&m).unwrap();
    for t in [3, rp.frames() / 2] {
        let s = clip_state(&mut d, &rp, t);
        let back = mirror_state(&mirror_state(&s));
        assert!(max_diff(&obs(&s), &obs(&back)) < 1e-9);
        // The mirror of the clip's state has the features of the mirrored clip's state.
        let sm = clip_state(&mut d, &rm, t);
        let (want, got) = (obs(&sm), obs(&mirror_state(&s)));
        let err = max_diff(&want[..SELF_OBS - 1], &got[..SELF_OBS - 1]);
        assert!(err < 0.05, "frame {t}: self features differ by {err}");
        // And the mirrored state is a real state: its bodies are where MuJoCo puts its qpos.
        let ms = mirror_state(&s);
        d.qpos_mut().copy_from_slice(&ms.qpos);
        d.qvel_mut().copy_from_slice(&ms.qvel);
        d.kinematics();
        let again = BodyState::from_data(&d);
        // Poses agree closely; velocities within what anny's slightly asymmetric skeleton
        // (left and right offsets differ by a fraction of a millimetre) leaves.
        let (oa, om) = (obs(&again), obs(&ms));
        let poses = 23 * 3 + 24 * 6;
        assert!(max_diff(&oa[..poses], &om[..poses]) < 1e-3, "mirrored qpos and bodies disagree");
        assert!(
            max_diff(&oa[poses..], &om[poses..]) < 2e-2,
            "mirrored qvel and body velocities disagree"
        );
    }
}

#[test]
fn the_action_mirror_is_an_involution_that_swaps_sides() {
    let a: Vec<f32> = (0..2 * HINGE_COUNT).map(|i| (i as f32 * 0.37).sin()).collect();
    let mut m = vec![0.0; a.len()];
    let mut back = vec![0.0; a.len()];
    features::mirror_actions(&a, &mut m);
    features::mirror_actions(&m, &mut back);
    assert_eq!(a, back);
    // L_Hip (body 1, hinges 0..3) takes R_Hip's (body 5, hinges 12..15) with y and z negated.
    assert_eq!(m[0], a[12]);
    assert_eq!(m[1], -a[13]);
    assert_eq!(m[2], -a[14]);
    assert_ne!(m, a);
}
