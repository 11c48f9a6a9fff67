//! 43 marker-like surface points (thesis 2.5.4: "43 keypoints on the body that resemble
//! motion capture markers"), named after the Vicon Plug-in Gait set they imitate.
//!
//! Each marker is a fixed mesh vertex: among the vertices that a bone dominates, the one
//! farthest along a direction from the bone's head (anny's rest body at the mean shape;
//! +X left, -Y forward, +Z up). The rule is in [`MARKERS`]; the indices it gives are checked
//! by a test, so they stay fixed.

use motionkit_body::BodyModel;
use motionkit_geometry::rot3::{self, V3};

/// Name, bone, direction.
pub const MARKERS: [(&str, &str, V3); 43] = [
    ("LFHD", "Head", [0.5, -1.0, 0.6]),
    ("RFHD", "Head", [-0.5, -1.0, 0.6]),
    ("LBHD", "Head", [0.5, 1.0, 0.6]),
    ("RBHD", "Head", [-0.5, 1.0, 0.6]),
    ("HEAD", "Head", [0.0, 0.0, 1.0]),
    ("C7", "Neck", [0.0, 1.0, 0.3]),
    ("T10", "Spine", [0.0, 1.0, 0.0]),
    ("CLAV", "Spine1", [0.0, -1.0, 0.4]),
    ("STRN", "Spine", [0.0, -1.0, 0.0]),
    ("RBAK", "Spine1", [-0.6, 1.0, 0.0]),
    ("LBAK", "Spine1", [0.6, 1.0, 0.0]),
    ("LSHO", "LeftShoulder", [0.4, 0.0, 1.0]),
    ("RSHO", "RightShoulder", [-0.4, 0.0, 1.0]),
    ("LUPA", "LeftArm", [1.0, 0.6, 0.0]),
    ("RUPA", "RightArm", [-1.0, 0.6, 0.0]),
    ("LELB", "LeftForeArm", [0.3, 1.0, 0.6]),
    ("RELB", "RightForeArm", [-0.3, 1.0, 0.6]),
    ("LFRM", "LeftForeArm", [1.0, 0.0, -0.6]),
    ("RFRM", "RightForeArm", [-1.0, 0.0, -0.6]),
    ("LWRA", "LeftHand", [0.3, -1.0, 0.3]),
    ("RWRA", "RightHand", [-0.3, -1.0, 0.3]),
    ("LWRB", "LeftHand", [0.3, 1.0, 0.3]),
    ("RWRB", "RightHand", [-0.3, 1.0, 0.3]),
    ("LFIN", "LeftHandFinger1", [0.3, 0.0, -1.0]),
    ("RFIN", "RightHandFinger1", [-0.3, 0.0, -1.0]),
    ("LASI", "Hips", [0.8, -1.0, 0.2]),
    ("RASI", "Hips", [-0.8, -1.0, 0.2]),
    ("LPSI", "Hips", [0.5, 1.0, 0.3]),
    ("RPSI", "Hips", [-0.5, 1.0, 0.3]),
    ("LTHI", "LeftUpLeg", [1.0, 0.0, -0.3]),
    ("RTHI", "RightUpLeg", [-1.0, 0.0, -0.3]),
    ("LKNE", "LeftLeg", [0.3, -1.0, 0.8]),
    ("RKNE", "RightLeg", [-0.3, -1.0, 0.8]),
    ("LTIB", "LeftLeg", [1.0, 0.0, -0.4]),
    ("RTIB", "RightLeg", [-1.0, 0.0, -0.4]),
    ("LANK", "LeftFoot", [1.0, 0.0, 0.3]),
    ("RANK", "RightFoot", [-1.0, 0.0, 0.3]),
    ("LHEE", "LeftFoot", [0.0, 1.0, -0.5]),
    ("RHEE", "RightFoot", [0.0, 1.0, -0.5]),
    ("LTOE", "LeftToeBase", [0.0, -1.0, 0.2]),
    ("RTOE", "RightToeBase", [0.0, -1.0, 0.2]),
    ("LMT5", "LeftToeBase", [1.0, -0.3, 0.0]),
    ("RMT5", "RightToeBase", [-1.0, -0.3, 0.0]),
];

/// The vertex of every marker.
pub fn marker_vertices(model: &BodyModel) -> Vec<usize> {
    let heads = model.rest_heads(&vec![0.0; model.beta_count()]);
    let k = model.influences;
    let dominant: Vec<usize> = (0..model.vertex_count())
        .map(|v| {
            let row = &model.skin_weights[v * k..(v + 1) * k];
            let best = (0..k).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap_or(0);
            model.skin_bones[v * k + best] as usize
        })
        .collect();
    MARKERS
        .iter()
        .map(|(name, bone, direction)| {
            let b = model.bone(bone).unwrap_or_else(|| panic!("marker {name}: bone {bone}"));
            let d = rot3::scale(*direction, 1.0 / rot3::norm(*direction));
            (0..model.vertex_count())
                .filter(|&v| dominant[v] == b)
                .max_by(|&p, &q| {
                    let at = |v: usize| {
                        let x = [0, 1, 2].map(|c| model.vertices[v * 3 + c] as f64);
                        rot3::dot(rot3::sub(x, heads[b]), d)
                    };
                    at(p).total_cmp(&at(q))
                })
                .unwrap_or_else(|| panic!("marker {name}: no vertex of {bone}"))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const PINNED: [usize; 43] = [
        11809, 5216, 7725, 1049, 881, 934, 10574, 809, 8522, 1620, 8276, 8150, 1480, 9988, 3336,
        10009, 3357, 10197, 3545, 10205, 3553, 10537, 3888, 9087, 2435, 10922, 4310, 10809, 4187,
        11244, 4642, 11238, 4632, 12853, 6272, 11412, 4810, 12783, 6202, 11519, 4917, 13180, 6600,
    ];

    #[test]
    fn markers_are_distinct_surface_points_where_their_names_say() {
        let model = BodyModel::load(&motionkit_body::model::default_dir()).unwrap();
        let v = marker_vertices(&model);
        // the vertices of the shipped body (a change of the rule or the mesh shows here)
        assert_eq!(v, PINNED);
        let mut sorted = v.clone();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(sorted.len(), 43, "distinct vertices");
        let at = |name: &str| {
            let i = v[MARKERS.iter().position(|m| m.0 == name).unwrap()];
            [0, 1, 2].map(|c| model.vertices[i * 3 + c] as f64)
        };
        // heights at rest (1.63 m body, soles near z = 0 of the model frame minus its offset)
        let sole = (0..model.vertex_count())
            .map(|i| model.vertices[i * 3 + 2] as f64)
            .fold(f64::INFINITY, f64::min);
        let h = |name: &str| at(name)[2] - sole;
        assert!(
            h("HEAD") > 1.55 && h("LTOE") < 0.08 && h("LHEE") < 0.08,
            "{} {}",
            h("HEAD"),
            h("LTOE")
        );
        assert!(h("LKNE") > 0.35 && h("LKNE") < 0.6 && h("LASI") > 0.8 && h("LASI") < 1.05);
        // left markers on the left (+X), front ones in front (-Y)
        for (l, r) in [("LSHO", "RSHO"), ("LASI", "RASI"), ("LANK", "RANK"), ("LWRA", "RWRA")] {
            assert!(at(l)[0] > 0.05 && at(r)[0] < -0.05, "{l}/{r}");
        }
        assert!(at("STRN")[1] < at("T10")[1] && at("LTOE")[1] < at("LHEE")[1]);
    }
}
