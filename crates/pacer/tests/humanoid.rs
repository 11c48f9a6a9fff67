//! The humanoid built from the body model, compiled by MuJoCo: joint layout, masses, inertias
//! and rest joints against the body model.

use std::sync::Arc;

use motionkit_body::BodyModel;
use motionkit_pacer::humanoid::{BODIES, BODY_COUNT, HINGE_COUNT, Humanoid, rest_vertices};
use motionkit_pacer::sim::{self, Data};

fn body_model() -> BodyModel {
    BodyModel::load(&motionkit_body::model::default_dir()).expect("shipped body model")
}

/// Volume of the closed rest mesh by the divergence theorem (the mesh has small holes at the
/// eyes and mouth, so this is a close estimate of the body's volume).
fn mesh_volume(model: &BodyModel, betas: &[f64]) -> f64 {
    let v = rest_vertices(model, betas);
    model
        .faces
        .chunks(3)
        .map(|f| {
            let [a, b, c] = [v[f[0] as usize], v[f[1] as usize], v[f[2] as usize]];
            (a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
                + a[2] * (b[0] * c[1] - b[1] * c[0]))
                / 6.0
        })
        .sum::<f64>()
        .abs()
}

#[test]
fn mujoco_compiles_the_humanoid_with_the_body_models_joints_and_masses() {
    let mj = sim::locate_or_setup().expect("MuJoCo library");
    let model = body_model();
    let mut heavy = vec![0.0; 16];
    heavy[0] = 2.0;
    heavy[1] = -1.5;
    for betas in [vec![0.0; 16], heavy] {
        let h = Humanoid::new(&model, &betas).unwrap();
        let m = Arc::new(mj.load_xml_text(&h.mjcf(1.0 / 120.0)).unwrap());
        assert_eq!(
            (m.nq(), m.nv(), m.nu(), m.nbody()),
            (7 + HINGE_COUNT, 6 + HINGE_COUNT, HINGE_COUNT, BODY_COUNT + 1)
        );
        assert!((m.timestep() - 1.0 / 120.0).abs() < 1e-12);
        // MuJoCo's masses (from geom volume and density) are the humanoid's.
        for (i, b) in h.bodies.iter().enumerate() {
            let got = m.body_mass()[i + 1];
            assert!((got - b.mass).abs() < 1e-3 * b.mass, "{}: {got} vs {}", b.def.name, b.mass);
            let inertia = &m.body_inertia()[(i + 1) * 3..(i + 2) * 3];
            assert!(inertia.iter().all(|&x| x > 0.0), "{}: inertia {inertia:?}", b.def.name);
        }
        // The total mass is the mesh's volume in water, within what capsules can fit.
        let water = 1000.0 * mesh_volume(&model, &h.betas);
        assert!(
            (h.total_mass / water - 1.0).abs() < 0.3,
            "mass {} kg against {} kg of mesh volume",
            h.total_mass,
            water
        );
        // At rest the bodies sit on the body model's joints, lifted so that the body stands on
        // the floor.
        let mut d = Data::new(&m).unwrap();
        d.kinematics();
        let heads = model.rest_heads(&h.betas);
        let lift = h.pelvis_height - heads[0][2];
        assert!(
            motionkit_pacer::motion::lowest_point(&h, &d).abs() < 1e-3,
            "qpos0 stands on the floor"
        );
        for (i, def) in BODIES.iter().enumerate() {
            let want = heads[model.bone(def.bone).unwrap()];
            let got = &d.xpos()[(i + 1) * 3..(i + 2) * 3];
            for a in 0..3 {
                let want = want[a] + if a == 2 { lift } else { 0.0 };
                assert!(
                    (got[a] - want).abs() < 1e-4,
                    "{} axis {a}: {} vs {want}",
                    def.name,
                    got[a]
                );
            }
        }
    }
}

#[test]
fn betas_out_of_range_are_refused_with_their_index() {
    let model = body_model();
    let e = Humanoid::new(&model, &[0.0, 9.0]).unwrap_err().to_string();
    assert!(e.contains("--betas") && e.contains("beta 1"), "{e}");
    let e = Humanoid::new(&model, &[0.0; 17]).unwrap_err().to_string();
    assert!(e.contains("17 betas"), "{e}");
    assert!(Humanoid::new(&model, &[f64::NAN]).is_err());
}

#[test]
fn a_retargeted_clip_puts_the_bodies_on_the_clips_joints_and_its_lowest_point_on_the_ground() {
    use motionkit_pacer::motion::{self, SMPL22_OF_BODY};
    let mj = sim::locate_or_setup().expect("MuJoCo library");
    let model = body_model();
    let data_dir = motionkit_base::assets::resolve(std::path::Path::new("data/humor-deepmimic"));
    let clip = motion::read_clips(&data_dir, &["walk".into()]).unwrap().remove(0);
    let h = Humanoid::new(&model, &clip.betas).unwrap();
    let m = Arc::new(mj.load_xml_text(&h.mjcf(1.0 / 120.0)).unwrap());
    let r = motion::retarget(&clip, &h, &m).unwrap();
    assert_eq!(r.frames(), clip.frames());
    let mut d = Data::new(&m).unwrap();
    let shift = clip.trans[0][2] - r.qpos[0][2];
    let mut lowest = f64::INFINITY;
    for t in [0, clip.frames() / 3, clip.frames() - 1] {
        d.qpos_mut().copy_from_slice(&r.qpos[t]);
        d.kinematics();
        for (b, j) in SMPL22_OF_BODY.iter().enumerate() {
            let Some(j) = j else { continue };
            let want = clip.joints[t][*j];
            let got = &d.xpos()[(b + 1) * 3..(b + 2) * 3];
            let err = ((got[0] - want[0]).powi(2)
                + (got[1] - want[1]).powi(2)
                + (got[2] + shift - want[2]).powi(2))
            .sqrt();
            assert!(
                err < 2e-3,
                "frame {t} {}: {got:?} vs {want:?} (shift {shift}, clip {})",
                BODIES[b].name,
                clip.name
            );
        }
    }
    for q in &r.qpos {
        d.qpos_mut().copy_from_slice(q);
        d.kinematics();
        lowest = lowest.min(motion::lowest_point(&h, &d));
    }
    assert!(lowest.abs() < 1e-9, "lowest point {lowest}");
    // Velocities integrate back to the motion.
    let dt = 1.0 / 30.0;
    for t in 1..r.frames() - 1 {
        let predicted = r.qpos[t - 1][0] + 2.0 * dt * r.qvel[t][0];
        assert!((predicted - r.qpos[t + 1][0]).abs() < 1e-9);
    }
}
