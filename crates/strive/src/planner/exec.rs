//! External planners: any executable speaking newline-delimited JSON on stdin/stdout.
//!
//! # Protocol (version 1)
//! Every message is one JSON object on one line. Coordinates are the map's (m, +y up); a state
//! is `[x, y, heading, speed]` (box centre, radians counter-clockwise from +x, m/s).
//!
//! 1. Episode start, motionkit -> planner:
//!    `{"type": "reset", "version": 1, "map": "/abs/path/maps/NAME.json", "map_name": "NAME",
//!      "dt": 0.2, "steps": 30, "past_dt": 0.5, "ego": {"id": str, "length": m, "width": m,
//!      "past": [state, ...]}}`.
//!    - `dt` is the re-planning step (0.2 s, 5 Hz) and `steps` the number of step messages
//!      that follow (30: a 6 s episode).
//!    - `ego.past` is the ego's recorded past at the scene rate, `past_dt` apart (0.5 s: 2 Hz
//!      for the SUMO scenes, 4 states over 1.5 s), oldest first; the last one is now.
//!    - The map file is the road network JSON documented in `motionkit_data::roadnet`.
//!
//!    Planner -> motionkit: `{"type": "ready"}`.
//! 2. `steps` times, motionkit -> planner:
//!    `{"type": "step", "step": k, "time": s, "ego": state, "agents": [{"id": str,
//!      "length": m, "width": m, "history": [state, ...]}]}`.
//!    - `time` is `k * dt`. `ego` is the planner's own previous answer (at step 0, the last
//!      state of `ego.past`): motionkit never moves the ego itself.
//!    - `history` holds each other vehicle's states every `dt` over the last 2 s, oldest first,
//!      the last one at `time`: only the past, never the future. It reaches back no further
//!      than the scene's recorded past, so it is shorter at first (8 states at step 0 when the
//!      past is 1.5 s long, growing by one per step) and 11 states from `time` = 0.6 s on.
//!
//!    Planner -> motionkit: `{"state": state}`, the ego's state `dt` later. Write it as one
//!    line and flush: a planner that buffers its output is timed out.
//! 3. Episode end, motionkit -> planner: `{"type": "end"}` (no answer).
//!
//! # Processes
//! motionkit starts the command (`sh -c CMD`) once per optimized scene, when that scene's first
//! episode begins, and keeps it for all the scene's episodes: every iteration of the attack (up
//! to a few hundred) is one episode. The scenes of a batch (`--batch`, default 8) are optimized
//! together, so that many planner processes run at the same time, stepped in parallel on
//! motionkit's threads; the process of a scene ends with the scene. A planner must therefore
//! keep no state across processes (files it writes, ports it binds) that another instance
//! would collide with.
//!
//! Lines the planner writes to stderr are kept and shown if it fails. A planner that exits,
//! answers something else, answers a state no vehicle can reach in `dt` (the attack config's
//! `ego_limits`), or takes longer than the timeout (`--planner-timeout`, default 10 s per
//! message) fails its scene with [`PlannerError`] (a crash names the exit status). The planner
//! runs in its own process group: whatever it starts is ended with it, and when motionkit is
//! interrupted (SIGINT, SIGTERM) it ends every planner first.
//!
//! Complete examples: `examples/planners/cautious.py` (Python, standard library only) and
//! `examples/planners/idm` (Rust, the Intelligent Driver Model; `cargo build --release -p
//! motionkit-example-idm-planner` builds `target/release/idm-planner`). Both are tested.

use std::io::{BufRead, BufReader, Write};
use std::os::unix::process::CommandExt;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::atomic::{AtomicI32, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, channel};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use serde_json::{Value, json};

use super::{EpisodeStart, Observation, Planner, PlannerError, State};

/// Process groups of the planners alive now (0 = free slot). Lock-free, so that a signal
/// handler can read it.
static LIVE_GROUPS: [AtomicI32; 256] = [const { AtomicI32::new(0) }; 256];

fn register_group(pgid: i32) {
    // more than 256 planners at once go unregistered: they are still ended with their episode
    let _ = LIVE_GROUPS
        .iter()
        .find(|slot| slot.compare_exchange(0, pgid, Ordering::SeqCst, Ordering::SeqCst).is_ok());
}

fn kill_group(pgid: i32) {
    // SAFETY: kill(2) with a negative pid signals that process group; no memory is touched.
    unsafe {
        libc::kill(-pgid, libc::SIGKILL);
    }
    if let Some(slot) = LIVE_GROUPS.iter().find(|slot| slot.load(Ordering::SeqCst) == pgid) {
        slot.store(0, Ordering::SeqCst);
    }
}

/// Kill every external planner still running, with all its children. Async-signal-safe: the
/// CLI calls it from its SIGINT/SIGTERM handler.
pub fn kill_all_planners() {
    for slot in &LIVE_GROUPS {
        let pgid = slot.swap(0, Ordering::SeqCst);
        if pgid > 0 {
            // SAFETY: as in `kill_group`.
            unsafe {
                libc::kill(-pgid, libc::SIGKILL);
            }
        }
    }
}

struct Proc {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<Option<String>>,
    stderr: Arc<Mutex<Vec<String>>>,
}

pub struct ExecPlanner {
    cmd: String,
    timeout: Duration,
    proc: Option<Proc>,
}

impl ExecPlanner {
    pub fn new(cmd: &str, timeout_s: f64) -> ExecPlanner {
        ExecPlanner {
            cmd: cmd.to_string(),
            timeout: Duration::from_secs_f64(timeout_s),
            proc: None,
        }
    }

    fn spawn(&mut self) -> Result<(), PlannerError> {
        // its own process group, so that ending it ends whatever it started
        let mut child = Command::new("sh")
            .arg("-c")
            .arg(&self.cmd)
            .process_group(0)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| PlannerError::Spawn(self.cmd.clone(), e.to_string()))?;
        register_group(child.id() as i32);
        let stdin = child.stdin.take().expect("piped stdin");
        let stdout = child.stdout.take().expect("piped stdout");
        let stderr = child.stderr.take().expect("piped stderr");
        let (tx, rx) = channel();
        std::thread::spawn(move || {
            let r = BufReader::new(stdout);
            for line in r.lines() {
                match line {
                    Ok(l) => {
                        if tx.send(Some(l)).is_err() {
                            return;
                        }
                    }
                    Err(_) => break,
                }
            }
            let _ = tx.send(None);
        });
        let log = Arc::new(Mutex::new(Vec::new()));
        let log2 = log.clone();
        std::thread::spawn(move || {
            for l in BufReader::new(stderr).lines().map_while(Result::ok) {
                let mut g = log2.lock().unwrap();
                g.push(l);
                if g.len() > 20 {
                    g.remove(0);
                }
            }
        });
        self.proc = Some(Proc { child, stdin, lines: rx, stderr: log });
        Ok(())
    }

    /// End the planner's whole process group and reap it.
    fn kill(&mut self) {
        if let Some(mut p) = self.proc.take() {
            kill_group(p.child.id() as i32);
            let _ = p.child.wait();
        }
    }

    /// How the process ended (waiting up to half a second for it) and the end of its stderr.
    fn crash_detail(&mut self) -> String {
        let Some(p) = self.proc.as_mut() else { return String::new() };
        let mut status = None;
        for _ in 0..50 {
            if let Ok(Some(s)) = p.child.try_wait() {
                status = Some(s);
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let status = match status {
            Some(s) => match s.code() {
                Some(code) => format!(" with exit status {code}"),
                None => format!(" ({s})"),
            },
            None => " (still running; it closed its output)".into(),
        };
        let tail = {
            let g = p.stderr.lock().unwrap();
            g.iter().rev().take(3).rev().cloned().collect::<Vec<_>>().join(" | ")
        };
        if tail.is_empty() { status } else { format!("{status}; its stderr: {tail}") }
    }

    fn fail(&mut self, e: PlannerError) -> PlannerError {
        self.kill();
        e
    }

    fn send(&mut self, msg: &Value) -> Result<(), PlannerError> {
        let p = self.proc.as_mut().expect("spawned");
        let mut line = msg.to_string();
        line.push('\n');
        if p.stdin.write_all(line.as_bytes()).and_then(|_| p.stdin.flush()).is_err() {
            let detail = self.crash_detail();
            return Err(self.fail(PlannerError::Crashed(self.cmd.clone(), detail)));
        }
        Ok(())
    }

    fn recv(&mut self) -> Result<Value, PlannerError> {
        let p = self.proc.as_mut().expect("spawned");
        match p.lines.recv_timeout(self.timeout) {
            Ok(Some(l)) => serde_json::from_str(&l).map_err(|_| {
                let shown: String = l.chars().take(120).collect();
                self.fail(PlannerError::Protocol(self.cmd.clone(), format!("not JSON: `{shown}`")))
            }),
            Ok(None) | Err(RecvTimeoutError::Disconnected) => {
                // let the stderr reader catch up with what the process wrote before it ended
                std::thread::sleep(Duration::from_millis(50));
                let detail = self.crash_detail();
                Err(self.fail(PlannerError::Crashed(self.cmd.clone(), detail)))
            }
            Err(RecvTimeoutError::Timeout) => {
                Err(self.fail(PlannerError::Timeout(self.cmd.clone(), self.timeout.as_secs_f64())))
            }
        }
    }
}

impl Drop for ExecPlanner {
    fn drop(&mut self) {
        if let Some(p) = self.proc.as_mut() {
            let _ = p.stdin.write_all(b"{\"type\": \"end\"}\n");
        }
        self.kill();
    }
}

fn state_json(s: &State) -> Value {
    json!([s[0], s[1], s[2], s[3]])
}

impl Planner for ExecPlanner {
    fn name(&self) -> String {
        format!("exec:{}", self.cmd)
    }

    fn reset(&mut self, start: &EpisodeStart) -> Result<(), PlannerError> {
        if self.proc.is_some() {
            let _ = self.send(&json!({"type": "end"}));
        }
        if self.proc.as_mut().is_none_or(|p| p.child.try_wait().ok().flatten().is_some()) {
            self.kill();
            self.spawn()?;
        }
        let map = std::fs::canonicalize(&start.map_file).unwrap_or(start.map_file.clone());
        let msg = json!({
            "type": "reset", "version": 1, "map": map.display().to_string(), "map_name": start.map_name,
            "dt": super::PLAN_DT, "steps": (start.steps as f64 * start.dt / super::PLAN_DT).round() as usize,
            "past_dt": start.dt,
            "ego": {"id": start.ego_id, "length": start.ego_lw.0, "width": start.ego_lw.1,
                    "past": start.ego_past.iter().map(state_json).collect::<Vec<_>>()},
        });
        self.send(&msg)?;
        let v = self.recv()?;
        if v.get("type").and_then(Value::as_str) != Some("ready") {
            return Err(self.fail(PlannerError::Protocol(
                self.cmd.clone(),
                format!("expected {{\"type\": \"ready\"}} after reset, got {v}"),
            )));
        }
        Ok(())
    }

    fn step(&mut self, obs: &Observation) -> Result<State, PlannerError> {
        let agents: Vec<Value> = obs
            .agents
            .iter()
            .map(|a| json!({"id": a.id, "length": a.length, "width": a.width, "history": a.history.iter().map(state_json).collect::<Vec<_>>()}))
            .collect();
        self.send(&json!({"type": "step", "step": obs.step, "time": obs.time, "ego": state_json(&obs.ego), "agents": agents}))?;
        let v = self.recv()?;
        let st = v.get("state").and_then(Value::as_array).and_then(|a| {
            if a.len() != 4 {
                return None;
            }
            let s: Vec<f64> = a.iter().filter_map(Value::as_f64).collect();
            (s.len() == 4 && s.iter().all(|x| x.is_finite())).then(|| [s[0], s[1], s[2], s[3]])
        });
        match st {
            Some(s) => Ok(s),
            None => {
                let shown: String = v.to_string().chars().take(120).collect();
                Err(self.fail(PlannerError::Protocol(self.cmd.clone(), format!("expected {{\"state\": [x, y, heading, speed]}} with finite numbers, got `{shown}`"))))
            }
        }
    }
}
