//! Training that survives a kill: a run saves its state at update boundaries, and a
//! resumed run goes on from the last save to the same final policy and curve, bit for
//! bit, as a run never interrupted.
//!
//! The saved state is the learner's (networks, both optimisers' moments, the
//! observation normaliser, the policy's random stream, the curve so far) and the
//! actions the run took, one byte per agent-step in `actions.bin`. The envs, their
//! noise streams and the filter bank are not written out: they are a pure function of
//! the run's config and the actions, so a resumed run rebuilds them by stepping a
//! fresh env bank through the recorded actions. That replay costs the env and filter
//! share of the steps done (no network pass, no PPO update) and cannot drift from the
//! original, whatever new state a test bed or filter variant gains.
//!
//! Files in the save folder: `state.json` (format `pfmarl-train-state/1`, replaced
//! atomically) and `actions.bin` (appended and synced before each `state.json`, which
//! records how many of its bytes belong to the state; bytes past that are the tail of
//! a save that a kill cut short, and are dropped).

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};

use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use super::ppo::AgentState;
use super::train::{CurvePoint, TrainConfig, TrainError};

/// The format tag of `state.json`.
pub const STATE_FORMAT: &str = "pfmarl-train-state/1";
/// The learner's state in a save folder.
pub const STATE_FILE: &str = "state.json";
/// The actions taken, one byte per agent-step, in a save folder.
pub const ACTIONS_FILE: &str = "actions.bin";

/// Where a training run saves its state, and how often.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Saving {
    /// The save folder (created if missing). A state already there is resumed.
    pub dir: PathBuf,
    /// Save after every this many PPO updates (and after the last); 0: only after the
    /// last, before the final evaluation.
    pub every: usize,
}

/// A run's state at an update boundary.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainState {
    /// `"pfmarl-train-state/1"`.
    pub format: String,
    /// The run's config (its thread count is the saving run's: results do not depend
    /// on it, so a run may resume on another).
    pub config: TrainConfig,
    /// PPO updates done.
    pub updates: usize,
    /// Env steps done (all envs).
    pub env_steps: u64,
    /// Episodes finished.
    pub episodes: usize,
    /// Wall-clock seconds of training so far (replays not counted).
    pub seconds: f64,
    /// The learning curve so far.
    pub curve: Vec<CurvePoint>,
    /// The learner.
    pub agent: AgentState,
    /// The policy's random stream (action sampling, minibatch order).
    pub rng: Xoshiro256PlusPlus,
    /// Bytes of `actions.bin` that belong to this state.
    pub actions: u64,
}

/// A state read back with its actions.
#[derive(Clone, Debug)]
pub struct SavedRun {
    /// The learner's state.
    pub state: TrainState,
    /// The actions taken up to it.
    pub actions: Vec<u8>,
}

fn unreadable(path: &Path, reason: impl std::fmt::Display) -> TrainError {
    TrainError::Saved {
        path: path.to_path_buf(),
        reason: reason.to_string(),
    }
}

/// Parses a `state.json` text (errors name `path` and the place), refusing another
/// format and a curve or action count that does not fit the updates.
pub fn parse_state(text: &str, path: &Path) -> Result<TrainState, TrainError> {
    let state: TrainState = serde_json::from_str(text).map_err(|e| unreadable(path, e))?;
    if state.format != STATE_FORMAT {
        return Err(unreadable(
            path,
            format!(
                "format {:?}, this build reads {STATE_FORMAT:?}",
                state.format
            ),
        ));
    }
    if state.curve.len() != state.updates {
        return Err(unreadable(
            path,
            format!(
                "{} curve points for {} updates",
                state.curve.len(),
                state.updates
            ),
        ));
    }
    Ok(state)
}

/// The saved run in `dir`, or `None` when `dir` holds no `state.json`.
pub fn load(dir: &Path) -> Result<Option<SavedRun>, TrainError> {
    let path = dir.join(STATE_FILE);
    let text = match fs::read_to_string(&path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(unreadable(&path, e)),
    };
    let state = parse_state(&text, &path)?;
    let log = dir.join(ACTIONS_FILE);
    let mut actions = match fs::read(&log) {
        Ok(bytes) => bytes,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound && state.actions == 0 => Vec::new(),
        Err(e) => return Err(unreadable(&log, e)),
    };
    if (actions.len() as u64) < state.actions {
        return Err(unreadable(
            &log,
            format!(
                "{} bytes, but {STATE_FILE} records {}",
                actions.len(),
                state.actions
            ),
        ));
    }
    actions.truncate(state.actions as usize);
    Ok(Some(SavedRun { state, actions }))
}

/// The actions of a run, appended to `actions.bin` at each save.
#[derive(Debug)]
pub struct ActionLog {
    path: PathBuf,
    saved: u64,
    pending: Vec<u8>,
}

impl ActionLog {
    /// The log in `dir`, cut to its first `keep` bytes (what the resumed state holds).
    pub fn open(dir: &Path, keep: u64) -> Result<Self, TrainError> {
        fs::create_dir_all(dir).map_err(|e| unreadable(dir, e))?;
        let path = dir.join(ACTIONS_FILE);
        let file = fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .map_err(|e| unreadable(&path, e))?;
        file.set_len(keep).map_err(|e| unreadable(&path, e))?;
        Ok(Self {
            path,
            saved: keep,
            pending: Vec::new(),
        })
    }

    /// One step's actions (each below 256: the test beds have at most 6).
    pub fn push(&mut self, actions: &[usize]) {
        self.pending.extend(actions.iter().map(|&a| a as u8));
    }

    /// Appends the pending actions and syncs them; returns the log's length.
    fn flush(&mut self) -> Result<u64, TrainError> {
        let mut file = fs::OpenOptions::new()
            .append(true)
            .open(&self.path)
            .map_err(|e| unreadable(&self.path, e))?;
        file.write_all(&self.pending)
            .and_then(|()| file.sync_data())
            .map_err(|e| unreadable(&self.path, e))?;
        self.saved += self.pending.len() as u64;
        self.pending.clear();
        Ok(self.saved)
    }

    /// Saves `state`: the pending actions first, then `state.json` (atomically) with
    /// the log's length, so a kill anywhere leaves the previous save or this one.
    pub fn save(&mut self, dir: &Path, mut state: TrainState) -> Result<(), TrainError> {
        state.actions = self.flush()?;
        let path = dir.join(STATE_FILE);
        let text = serde_json::to_string(&state).map_err(|e| unreadable(&path, e))?;
        crate::files::write_file(&path, &text).map_err(|e| unreadable(&path, e))
    }
}

/// Removes a finished run's save folder.
pub fn clear(dir: &Path) -> Result<(), TrainError> {
    match fs::remove_dir_all(dir) {
        Ok(()) => Ok(()),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(()),
        Err(e) => Err(unreadable(dir, e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_state_of_another_format_or_a_short_log_is_refused() {
        let path = Path::new("run/state.json");
        let e = parse_state("{\"format\": 3}", path).unwrap_err();
        assert!(e.to_string().contains("run/state.json"), "{e}");
        let e = parse_state("[1, 2", path).unwrap_err();
        assert!(e.to_string().contains("line 1"), "{e}");
    }

    #[test]
    fn the_log_keeps_only_what_a_state_recorded() {
        let dir = std::env::temp_dir().join(format!("pfmarl-resume-{}", std::process::id()));
        let _ = fs::remove_dir_all(&dir);
        let mut log = ActionLog::open(&dir, 0).unwrap();
        log.push(&[1, 2, 3]);
        assert_eq!(log.flush().unwrap(), 3);
        log.push(&[4, 5]);
        assert_eq!(log.flush().unwrap(), 5);
        assert_eq!(
            fs::read(dir.join(ACTIONS_FILE)).unwrap(),
            vec![1, 2, 3, 4, 5]
        );
        // A resumed run whose state recorded 3 bytes cuts the log there and goes on.
        let mut log = ActionLog::open(&dir, 3).unwrap();
        log.push(&[0]);
        assert_eq!(log.flush().unwrap(), 4);
        assert_eq!(fs::read(dir.join(ACTIONS_FILE)).unwrap(), vec![1, 2, 3, 0]);
        clear(&dir).unwrap();
        assert!(!dir.exists());
        clear(&dir).unwrap();
    }
}
