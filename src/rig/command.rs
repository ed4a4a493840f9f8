//! The `command` rig bridge: every motion is one run of a configured executable.
//!
//! Protocol (what the executable must do):
//! - `PROGRAM [ARGS..] move X Y Z TOLERANCE` — drive to `(X, Y, Z)` metres, return when settled;
//! - `PROGRAM [ARGS..] home` — drive to the reference position;
//! - `PROGRAM [ARGS..] position` — report the position without moving;
//! - `PROGRAM [ARGS..] stop` — halt at once.
//!
//! Exit code 0 means success; `move`, `home` and `position` then print the reached position
//! as the last non-empty line of standard output: three numbers separated by spaces or commas,
//! optionally in brackets (`1.0 2.0 0.5`, `[1.0, 2.0, 0.5]`). Any other exit code is a drive
//! fault whose message carries the last line of standard error. A run longer than the move's
//! timeout is killed and reported as `Timeout`.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::sync::Arc;
use std::time::Duration;

use serde::Deserialize;
use wheat3dgs_hal::{Arrival, Clock, ConfigIssue, HalError, MoveRequest, Rig, RigInfo};

use super::{check_reached, TravelLimits};

/// Settings of the `command` bridge (`rig.motion.command` in the daemon config).
#[derive(Clone, Debug, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CommandRigSettings {
    /// The executable (absolute, or found on `PATH`).
    pub program: PathBuf,
    /// Arguments placed before the verb (e.g. a serial port).
    #[serde(default)]
    pub args: Vec<String>,
    /// Time limit of `position` and `stop`, seconds (moves use the move's timeout).
    #[serde(default = "default_query_timeout_s")]
    pub query_timeout_s: f64,
    /// Lower corner of the reachable box, metres.
    pub travel_min_m: [f64; 3],
    /// Upper corner of the reachable box, metres.
    pub travel_max_m: [f64; 3],
    /// Home position, metres.
    pub home_m: [f64; 3],
}

fn default_query_timeout_s() -> f64 {
    10.0
}

impl CommandRigSettings {
    /// The travel box and home.
    pub fn limits(&self) -> TravelLimits {
        TravelLimits { travel_min_m: self.travel_min_m, travel_max_m: self.travel_max_m, home_m: self.home_m }
    }

    /// Problems, keys relative to this struct.
    pub fn validate(&self) -> Vec<ConfigIssue> {
        let mut v = self.limits().validate();
        if self.program.as_os_str().is_empty() {
            v.push(ConfigIssue::new("program", "must name an executable"));
        } else if self.program.components().count() > 1 && !self.program.is_file() {
            v.push(ConfigIssue::new("program", format!("{} does not exist", self.program.display())));
        }
        if !(self.query_timeout_s > 0.0 && self.query_timeout_s.is_finite()) {
            v.push(ConfigIssue::new(
                "query_timeout_s",
                format!("must be > 0, found {}", self.query_timeout_s),
            ));
        }
        v
    }
}

/// A rig driven by running an executable per motion.
pub struct CommandRig {
    info: RigInfo,
    settings: CommandRigSettings,
    clock: Arc<dyn Clock>,
}

impl CommandRig {
    /// A bridge for the rig called `id`; `InvalidConfig` for bad settings.
    pub fn new(id: &str, settings: CommandRigSettings, clock: Arc<dyn Clock>) -> Result<Self, HalError> {
        let issues = settings.validate();
        if !issues.is_empty() {
            return Err(HalError::from_issues(&format!("command rig {id}"), &issues));
        }
        let info = settings.limits().rig_info(id, &format!("command bridge: {}", settings.program.display()));
        Ok(CommandRig { info, settings, clock })
    }

    /// Runs the program with `verb_args`, waiting at most `timeout`; the standard output on
    /// exit code 0.
    fn run(&self, verb_args: &[String], timeout: Duration) -> Result<String, HalError> {
        let id = &self.info.id;
        let shown = format!("{} {}", self.settings.program.display(), verb_args.join(" "));
        let mut child = Command::new(&self.settings.program)
            .args(&self.settings.args)
            .args(verb_args)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| HalError::other(format!("rig {id}: cannot run `{shown}`: {e}")).with_source(e))?;
        let out = drain(child.stdout.take());
        let err = drain(child.stderr.take());
        let status = wait_with_timeout(&mut child, timeout)
            .map_err(|e| HalError::other(format!("rig {id}: waiting for `{shown}`: {e}")).with_source(e))?;
        let Some(status) = status else {
            let _ = child.kill();
            let _ = child.wait();
            return Err(HalError::timeout(format!(
                "rig {id}: `{shown}` did not finish within {:.1} s (killed)",
                timeout.as_secs_f64()
            )));
        };
        let stdout = out.join().unwrap_or_default();
        let stderr = err.join().unwrap_or_default();
        if status.success() {
            Ok(stdout)
        } else {
            let last = last_line(&stderr).unwrap_or("no message on standard error");
            let code = status.code().map_or_else(|| "a signal".to_string(), |c| format!("code {c}"));
            Err(HalError::other(format!("rig {id}: `{shown}` failed with {code}: {last}")))
        }
    }

    fn run_for_position(&self, verb_args: &[String], timeout: Duration) -> Result<[f64; 3], HalError> {
        let out = self.run(verb_args, timeout)?;
        parse_position(&out).map_err(|e| {
            HalError::other(format!(
                "rig {}: `{}` output: {e}",
                self.info.id,
                self.settings.program.display()
            ))
        })
    }

    fn go(
        &mut self,
        target: [f64; 3],
        tolerance_m: f64,
        timeout: Duration,
        verb: Vec<String>,
    ) -> Result<Arrival, HalError> {
        let start = self.clock.now();
        let reached = self.run_for_position(&verb, timeout)?;
        let error_m = check_reached(&self.info.id, target, reached, tolerance_m)?;
        Ok(Arrival {
            position_m: reached,
            error_m,
            elapsed: self.clock.now().saturating_sub(start),
            settle_attempts: 1,
        })
    }
}

impl Rig for CommandRig {
    fn info(&self) -> &RigInfo {
        &self.info
    }

    fn position(&mut self) -> Result<[f64; 3], HalError> {
        self.run_for_position(
            &["position".to_string()],
            Duration::from_secs_f64(self.settings.query_timeout_s),
        )
    }

    fn move_to(&mut self, request: &MoveRequest) -> Result<Arrival, HalError> {
        request.validate()?;
        self.info.check_target(request.target_m)?;
        let t = request.target_m;
        let verb = [
            "move".to_string(),
            t[0].to_string(),
            t[1].to_string(),
            t[2].to_string(),
            request.tolerance_m.to_string(),
        ];
        self.go(t, request.tolerance_m, request.timeout, verb.to_vec())
    }

    fn home(&mut self, timeout: Duration) -> Result<Arrival, HalError> {
        // Home has no request tolerance; accept 1 cm (the daemon's default move tolerance).
        self.go(self.info.home_m, 0.01, timeout, vec!["home".to_string()])
    }

    fn stop(&mut self) -> Result<(), HalError> {
        self.run(&["stop".to_string()], Duration::from_secs_f64(self.settings.query_timeout_s)).map(|_| ())
    }
}

/// Reads a pipe to the end on a helper thread (so a chatty child cannot block on a full pipe).
fn drain<R: Read + Send + 'static>(pipe: Option<R>) -> std::thread::JoinHandle<String> {
    std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(mut p) = pipe {
            let mut buf = Vec::new();
            let _ = p.read_to_end(&mut buf);
            s = String::from_utf8_lossy(&buf).into_owned();
        }
        s
    })
}

/// Waits for `child` up to `timeout`, polling every 5 ms; `None` on timeout. Child processes
/// run on real time whatever the rig's clock says, so this waits on real time.
fn wait_with_timeout(
    child: &mut Child,
    timeout: Duration,
) -> std::io::Result<Option<std::process::ExitStatus>> {
    let start = std::time::Instant::now();
    loop {
        if let Some(s) = child.try_wait()? {
            return Ok(Some(s));
        }
        if start.elapsed() >= timeout {
            return Ok(None);
        }
        std::thread::sleep(Duration::from_millis(5).min(timeout.saturating_sub(start.elapsed())));
    }
}

fn last_line(s: &str) -> Option<&str> {
    s.lines().map(str::trim).rfind(|l| !l.is_empty())
}

/// The position on the last non-empty line of `out`: three finite numbers separated by
/// whitespace and/or commas, optionally in brackets.
pub fn parse_position(out: &str) -> Result<[f64; 3], String> {
    let line =
        last_line(out).ok_or_else(|| "expected a position line \"X Y Z\", found no output".to_string())?;
    let inner = line.trim_start_matches('[').trim_end_matches(']');
    let nums: Vec<&str> =
        inner.split(|c: char| c == ',' || c.is_whitespace()).filter(|s| !s.is_empty()).collect();
    let bad = || format!("expected a position line \"X Y Z\" (metres), found {line:?}");
    if nums.len() != 3 {
        return Err(bad());
    }
    let mut p = [0.0; 3];
    for (slot, n) in p.iter_mut().zip(&nums) {
        *slot = n.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(bad)?;
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn positions_parse_in_every_documented_spelling() {
        for s in ["1 2 3", "moving...\n[1, 2, 3]\n\n", "1,2,3", "  1.0\t2.0  3.0 "] {
            assert_eq!(parse_position(s), Ok([1.0, 2.0, 3.0]), "{s:?}");
        }
        for (s, text) in
            [("", "found no output"), ("1 2", "found \"1 2\""), ("1 2 x", "\"1 2 x\""), ("1 2 NaN", "NaN")]
        {
            let e = parse_position(s).expect_err("rejected");
            assert!(e.contains(text), "{s:?}: {e}");
        }
    }

    #[test]
    fn settings_report_missing_program_and_bad_timeout() {
        let s: CommandRigSettings = toml::from_str(
            "program = \"/nonexistent/rigctl\"\nquery_timeout_s = 0.0\n\
             travel_min_m = [0.0, 0.0, 0.0]\ntravel_max_m = [1.0, 1.0, 1.0]\nhome_m = [0.0, 0.0, 0.5]",
        )
        .expect("parses");
        let keys: Vec<String> = s.validate().into_iter().map(|i| i.path).collect();
        assert_eq!(keys, ["program", "query_timeout_s"]);
    }
}
