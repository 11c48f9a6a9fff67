//! BVH motion capture files (CMU, Blender, most DCC tools): parsing with errors naming file and
//! line, forward kinematics of the parsed skeleton, and writing.
//!
//! Semantics: a joint's world transform is its parent's times `T(offset) R(channels)`, the
//! rotation channels multiplied in the order they are listed (`Zrotation Xrotation
//! Yrotation` = `Rz Rx Ry`), angles in degrees. The root's position channels give its
//! position (added to its offset, which CMU files leave at 0).

use std::path::Path;

use motionkit_base::{Error, Result};
use motionkit_geometry::rot3::{self, Mat3, V3};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Channel {
    Xposition,
    Yposition,
    Zposition,
    Xrotation,
    Yrotation,
    Zrotation,
}

impl Channel {
    fn parse(s: &str) -> Option<Channel> {
        Some(match s {
            "Xposition" => Channel::Xposition,
            "Yposition" => Channel::Yposition,
            "Zposition" => Channel::Zposition,
            "Xrotation" => Channel::Xrotation,
            "Yrotation" => Channel::Yrotation,
            "Zrotation" => Channel::Zrotation,
            _ => return None,
        })
    }
    fn name(self) -> &'static str {
        match self {
            Channel::Xposition => "Xposition",
            Channel::Yposition => "Yposition",
            Channel::Zposition => "Zposition",
            Channel::Xrotation => "Xrotation",
            Channel::Yrotation => "Yrotation",
            Channel::Zrotation => "Zrotation",
        }
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct BvhJoint {
    pub name: String,
    pub parent: Option<usize>,
    pub offset: V3,
    pub channels: Vec<Channel>,
    /// Offset of the joint's "End Site", if it has one.
    pub end_site: Option<V3>,
    /// Index of this joint's first channel in a frame row.
    pub first_channel: usize,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Bvh {
    pub joints: Vec<BvhJoint>,
    /// Seconds per frame.
    pub frame_time: f64,
    /// One row of channel values per frame.
    pub frames: Vec<Vec<f64>>,
}

struct Tokens<'a> {
    items: Vec<(usize, &'a str)>,
    at: usize,
    path: &'a str,
}

impl<'a> Tokens<'a> {
    fn err(&self, msg: impl std::fmt::Display) -> Error {
        let line =
            self.items.get(self.at.min(self.items.len().saturating_sub(1))).map_or(0, |t| t.0);
        Error::invalid(format!("{}:{line}", self.path), msg)
    }
    fn next(&mut self, what: &str) -> Result<&'a str> {
        let t = self
            .items
            .get(self.at)
            .map(|t| t.1)
            .ok_or_else(|| self.err(format!("file ends where {what} was expected")))?;
        self.at += 1;
        Ok(t)
    }
    fn expect(&mut self, word: &str) -> Result<()> {
        let t = self.next(&format!("'{word}'"))?;
        if t != word {
            self.at -= 1;
            return Err(self.err(format!("found '{t}', expected '{word}'")));
        }
        Ok(())
    }
    fn number(&mut self, what: &str) -> Result<f64> {
        let t = self.next(what)?;
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => {
                self.at -= 1;
                Err(self.err(format!("{what}: '{t}' is not a finite number")))
            }
        }
    }
    fn vector(&mut self, what: &str) -> Result<V3> {
        Ok([self.number(what)?, self.number(what)?, self.number(what)?])
    }
}

impl Bvh {
    pub fn read(path: &Path) -> Result<Bvh> {
        let text = motionkit_base::fs::read_text(path)?;
        Bvh::parse(&text, &path.display().to_string())
    }

    /// Parse BVH text; `path` names the source in errors.
    pub fn parse(text: &str, path: &str) -> Result<Bvh> {
        let items = text
            .lines()
            .enumerate()
            .flat_map(|(i, l)| l.split_whitespace().map(move |t| (i + 1, t)))
            .collect();
        let mut t = Tokens { items, at: 0, path };
        t.expect("HIERARCHY")?;
        t.expect("ROOT")?;
        let mut joints = Vec::new();
        parse_joint(&mut t, &mut joints, None)?;
        t.expect("MOTION")?;
        t.expect("Frames:")?;
        let n = t.number("frame count")?;
        if n < 1.0 || n.fract() != 0.0 {
            return Err(t.err(format!("Frames: {n}, expected a positive whole number")));
        }
        t.expect("Frame")?;
        t.expect("Time:")?;
        let frame_time = t.number("frame time")?;
        if frame_time <= 0.0 {
            return Err(t.err(format!("Frame Time: {frame_time}, expected a positive number of seconds (a frame rate of 0 is not a clip)")));
        }
        let width: usize = joints.iter().map(|j: &BvhJoint| j.channels.len()).sum();
        let mut frames = Vec::with_capacity(n as usize);
        for f in 0..n as usize {
            let row = (0..width)
                .map(|_| t.number(&format!("frame {f} channel value")))
                .collect::<Result<Vec<f64>>>()?;
            frames.push(row);
        }
        if t.at < t.items.len() {
            return Err(
                t.err(format!("{} values after the {n} declared frames", t.items.len() - t.at))
            );
        }
        Ok(Bvh { joints, frame_time, frames })
    }

    /// Local rotation of `joint` at `frame` (product of its rotation channels).
    pub fn local_rotation(&self, frame: usize, joint: usize) -> Mat3 {
        let j = &self.joints[joint];
        let mut m = rot3::IDENTITY;
        for (k, c) in j.channels.iter().enumerate() {
            let a = self.frames[frame][j.first_channel + k].to_radians();
            let r = match c {
                Channel::Xrotation => rot3::rot_x(a),
                Channel::Yrotation => rot3::rot_y(a),
                Channel::Zrotation => rot3::rot_z(a),
                _ => continue,
            };
            m = rot3::mul(&m, &r);
        }
        m
    }

    /// Local translation of `joint` at `frame`: offset plus its position channels.
    pub fn local_translation(&self, frame: usize, joint: usize) -> V3 {
        let j = &self.joints[joint];
        let mut p = j.offset;
        for (k, c) in j.channels.iter().enumerate() {
            let v = self.frames[frame][j.first_channel + k];
            match c {
                Channel::Xposition => p[0] += v,
                Channel::Yposition => p[1] += v,
                Channel::Zposition => p[2] += v,
                _ => {}
            }
        }
        p
    }

    /// World rotation and position of every joint at `frame`.
    pub fn global(&self, frame: usize) -> Vec<(Mat3, V3)> {
        let mut out: Vec<(Mat3, V3)> = Vec::with_capacity(self.joints.len());
        for (i, j) in self.joints.iter().enumerate() {
            let r = self.local_rotation(frame, i);
            let t = self.local_translation(frame, i);
            out.push(match j.parent {
                None => (r, t),
                Some(p) => {
                    let (gr, gt) = out[p];
                    (rot3::mul(&gr, &r), rot3::add(gt, rot3::apply(&gr, t)))
                }
            });
        }
        out
    }

    /// BVH text (6 decimals).
    pub fn to_text(&self) -> String {
        let mut s = String::from("HIERARCHY\n");
        write_joint(self, 0, 0, &mut s);
        s.push_str(&format!(
            "MOTION\nFrames: {}\nFrame Time: {:.8}\n",
            self.frames.len(),
            self.frame_time
        ));
        for row in &self.frames {
            let vals: Vec<String> = row.iter().map(|v| format!("{v:.6}")).collect();
            s.push_str(&vals.join(" "));
            s.push('\n');
        }
        s
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        motionkit_base::fs::write_atomic(path, self.to_text().as_bytes())
    }
}

fn parse_joint(t: &mut Tokens, joints: &mut Vec<BvhJoint>, parent: Option<usize>) -> Result<()> {
    let name = t.next("joint name")?.to_string();
    if joints.iter().any(|j| j.name == name) {
        return Err(t.err(format!("joint '{name}' is defined twice")));
    }
    t.expect("{")?;
    t.expect("OFFSET")?;
    let offset = t.vector("OFFSET")?;
    t.expect("CHANNELS")?;
    let n = t.number("channel count")?;
    if !(0.0..=6.0).contains(&n) || n.fract() != 0.0 {
        return Err(t.err(format!("CHANNELS {n}, expected 0 to 6")));
    }
    let mut channels = Vec::new();
    for _ in 0..n as usize {
        let c = t.next("channel name")?;
        channels.push(Channel::parse(c).ok_or_else(|| {
            t.at -= 1;
            t.err(format!("unknown channel '{c}' (expected X/Y/Z position or rotation)"))
        })?);
    }
    let first_channel = joints.iter().map(|j| j.channels.len()).sum();
    let index = joints.len();
    joints.push(BvhJoint { name, parent, offset, channels, end_site: None, first_channel });
    loop {
        match t.next("JOINT, End Site or '}'")? {
            "JOINT" => parse_joint(t, joints, Some(index))?,
            "End" => {
                t.expect("Site")?;
                t.expect("{")?;
                t.expect("OFFSET")?;
                joints[index].end_site = Some(t.vector("End Site OFFSET")?);
                t.expect("}")?;
            }
            "}" => return Ok(()),
            other => {
                t.at -= 1;
                return Err(t.err(format!("found '{other}', expected JOINT, End Site or '}}'")));
            }
        }
    }
}

fn write_joint(b: &Bvh, i: usize, depth: usize, s: &mut String) {
    let j = &b.joints[i];
    let pad = "  ".repeat(depth);
    let kind = if j.parent.is_none() { "ROOT" } else { "JOINT" };
    s.push_str(&format!("{pad}{kind} {}\n{pad}{{\n", j.name));
    let o = j.offset;
    s.push_str(&format!("{pad}  OFFSET {:.6} {:.6} {:.6}\n", o[0], o[1], o[2]));
    let names: Vec<&str> = j.channels.iter().map(|c| c.name()).collect();
    s.push_str(&format!("{pad}  CHANNELS {} {}\n", names.len(), names.join(" ")));
    for (c, child) in b.joints.iter().enumerate() {
        if child.parent == Some(i) {
            write_joint(b, c, depth + 1, s);
        }
    }
    if let Some(e) = j.end_site {
        s.push_str(&format!(
            "{pad}  End Site\n{pad}  {{\n{pad}    OFFSET {:.6} {:.6} {:.6}\n{pad}  }}\n",
            e[0], e[1], e[2]
        ));
    }
    s.push_str(&format!("{pad}}}\n"));
}

#[cfg(test)]
mod tests {
    use super::*;

    const CLIP: &str = "HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Leg
  {
    OFFSET 0 -1 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.0333333
1 2 3 0 0 0 0 0 0
1 2 3 90 0 0 0 0 90
";

    #[test]
    fn parses_runs_kinematics_and_round_trips() {
        let b = Bvh::parse(CLIP, "clip.bvh").unwrap();
        assert_eq!(b.joints.len(), 2);
        assert_eq!(b.joints[1].first_channel, 6);
        let g = b.global(1);
        // root turned 90 deg about z: the leg offset (0,-1,0) points along +x
        assert!(rot3::norm(rot3::sub(g[1].1, [2.0, 2.0, 3.0])) < 1e-12, "{:?}", g[1].1);
        let again = Bvh::parse(&b.to_text(), "again.bvh").unwrap();
        assert_eq!(again.joints, b.joints);
        assert!((again.frame_time - b.frame_time).abs() < 1e-7);
    }

    #[test]
    fn malformed_files_name_the_line_and_problem() {
        let e = |text: &str| Bvh::parse(text, "x.bvh").unwrap_err().to_string();
        assert!(
            e(&CLIP.replace(
                "Zrotation Xrotation Yrotation\n    End",
                "Zrotation Xrotation Qrotation\n    End"
            ))
            .contains("x.bvh:9")
        );
        assert!(
            e(&CLIP.replace("Frame Time: 0.0333333", "Frame Time: 0")).contains("frame rate of 0")
        );
        assert!(e(&CLIP.replace("1 2 3 90 0 0 0 0 90", "1 2 3 90 0 0 0 0")).contains("file ends"));
        assert!(
            e(&CLIP.replace("1 2 3 90 0 0 0 0 90", "1 2 3 90 0 0 0 0 nan"))
                .contains("not a finite number")
        );
    }
}
