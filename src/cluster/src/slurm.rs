//! The Slurm client: `sbatch`, `squeue`, `scontrol`, `sacct` and `scancel` run as commands
//! (locally, or behind `command_prefix` such as `ssh login1`), each bounded by a timeout.
//!
//! A job's state is read from `squeue` while Slurm still lists it, then from `scontrol show
//! job` (finished jobs stay there for `MinJobAge`), then from `sacct` (accounting, where the
//! cluster keeps it). A job none of them knows any more is [`JobState::Unknown`]: the caller
//! decides from the files it left.

use std::io::Read;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

/// What went wrong talking to Slurm.
#[derive(Debug, thiserror::Error)]
pub enum SlurmError {
    /// The command could not run or did not answer in time, or Slurm says its controller
    /// cannot be reached: the cluster is unreachable (retry later, fall back eventually).
    #[error("slurm unreachable: {0}")]
    Unreachable(String),
    /// Slurm answered and refused (bad partition, bad script, invalid job id...).
    #[error("slurm refused: {0}")]
    Refused(String),
}

/// The kind of a [`SlurmError`], for callers that branch on it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorKind {
    Unreachable,
    Refused,
}

impl SlurmError {
    pub fn kind(&self) -> ErrorKind {
        match self {
            SlurmError::Unreachable(_) => ErrorKind::Unreachable,
            SlurmError::Refused(_) => ErrorKind::Refused,
        }
    }
}

/// A Slurm job's state, as `squeue`/`scontrol`/`sacct` name it (JOB STATE CODES, squeue(1)).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum JobState {
    Pending,
    Running,
    /// Finishing up (COMPLETING, STAGE_OUT...): not terminal yet.
    Completing,
    Completed,
    Failed,
    Cancelled,
    Timeout,
    OutOfMemory,
    NodeFail,
    /// Any other terminal state (BOOT_FAIL, DEADLINE, PREEMPTED, REVOKED...), as Slurm names it.
    OtherEnded(String),
    /// No source knows the job any more.
    Unknown,
}

impl JobState {
    /// Parses a state word (`RUNNING`, `CANCELLED by 0`, `COMPLETED`...).
    pub fn parse(s: &str) -> JobState {
        let word = s.split_whitespace().next().unwrap_or("").trim_end_matches('+').to_ascii_uppercase();
        match word.as_str() {
            "PENDING" | "PD" | "CONFIGURING" | "CF" | "REQUEUED" | "REQUEUE_HOLD" | "REQUEUE_FED"
            | "RESIZING" | "SUSPENDED" | "S" | "STOPPED" | "ST" | "RESV_DEL_HOLD" | "SIGNALING" => {
                JobState::Pending
            }
            "RUNNING" | "R" => JobState::Running,
            "COMPLETING" | "CG" | "STAGE_OUT" | "SO" => JobState::Completing,
            "COMPLETED" | "CD" => JobState::Completed,
            "FAILED" | "F" => JobState::Failed,
            "CANCELLED" | "CA" => JobState::Cancelled,
            "TIMEOUT" | "TO" => JobState::Timeout,
            "OUT_OF_MEMORY" | "OOM" => JobState::OutOfMemory,
            "NODE_FAIL" | "NF" => JobState::NodeFail,
            "" => JobState::Unknown,
            other => JobState::OtherEnded(other.to_string()),
        }
    }

    /// The job will not change any more.
    pub fn is_terminal(&self) -> bool {
        !matches!(self, JobState::Pending | JobState::Running | JobState::Completing)
    }

    /// How Slurm spells it (for messages and the state database).
    pub fn name(&self) -> &str {
        match self {
            JobState::Pending => "PENDING",
            JobState::Running => "RUNNING",
            JobState::Completing => "COMPLETING",
            JobState::Completed => "COMPLETED",
            JobState::Failed => "FAILED",
            JobState::Cancelled => "CANCELLED",
            JobState::Timeout => "TIMEOUT",
            JobState::OutOfMemory => "OUT_OF_MEMORY",
            JobState::NodeFail => "NODE_FAIL",
            JobState::OtherEnded(s) => s,
            JobState::Unknown => "UNKNOWN",
        }
    }
}

/// What a command printed and how it ended.
#[derive(Clone, Debug)]
struct Output {
    ok: bool,
    stdout: String,
    stderr: String,
}

/// Phrases of Slurm's clients meaning the controller (not the request) is the problem.
const UNREACHABLE: &[&str] = &[
    "unable to contact slurm controller",
    "connection refused",
    "socket timed out",
    "slurm_receive_msg",
    "communication connection failure",
    "could not establish a configuration source",
    "zero bytes were transmitted or received",
    "unable to establish controller machine",
    "could not resolve hostname",
    "connection timed out",
    "no route to host",
];

fn looks_unreachable(text: &str) -> bool {
    let t = text.to_ascii_lowercase();
    UNREACHABLE.iter().any(|p| t.contains(p))
}

/// The Slurm commands of one cluster.
#[derive(Clone, Debug)]
pub struct Slurm {
    prefix: Vec<String>,
    timeout: Duration,
}

impl Slurm {
    /// `prefix`: words run before each Slurm command (empty: run here); `timeout`: the most
    /// any command may take.
    pub fn new(prefix: Vec<String>, timeout: Duration) -> Slurm {
        Slurm { prefix, timeout }
    }

    fn run(&self, program: &str, args: &[&str]) -> Result<Output, SlurmError> {
        let mut words: Vec<&str> = self.prefix.iter().map(String::as_str).collect();
        words.push(program);
        words.extend_from_slice(args);
        let shown = words.join(" ");
        let mut child = Command::new(words[0])
            .args(&words[1..])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| SlurmError::Unreachable(format!("{}: cannot run: {e}", words[0])))?;
        // Readers on their own threads, so a chatty command cannot fill a pipe and stall.
        let mut out_pipe = child.stdout.take();
        let mut err_pipe = child.stderr.take();
        let out_t = std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(p) = out_pipe.as_mut() {
                let _ = p.read_to_string(&mut s);
            }
            s
        });
        let err_t = std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(p) = err_pipe.as_mut() {
                let _ = p.read_to_string(&mut s);
            }
            s
        });
        let start = Instant::now();
        let status = loop {
            match child.try_wait() {
                Ok(Some(s)) => break s,
                Ok(None) if start.elapsed() >= self.timeout => {
                    let _ = child.kill();
                    let _ = child.wait();
                    return Err(SlurmError::Unreachable(format!(
                        "`{shown}` did not answer within {:.0} s",
                        self.timeout.as_secs_f64()
                    )));
                }
                Ok(None) => std::thread::sleep(Duration::from_millis(20)),
                Err(e) => return Err(SlurmError::Unreachable(format!("`{shown}`: {e}"))),
            }
        };
        let stdout = out_t.join().unwrap_or_default();
        let stderr = err_t.join().unwrap_or_default();
        tracing::debug!(command = %shown, ok = status.success(), "slurm command");
        Ok(Output { ok: status.success(), stdout, stderr })
    }

    /// The error of a failed command: unreachable or refused, with its first line of stderr.
    fn failed(program: &str, out: &Output) -> SlurmError {
        let text = if out.stderr.trim().is_empty() { &out.stdout } else { &out.stderr };
        let line = text.lines().find(|l| !l.trim().is_empty()).unwrap_or("no message").trim();
        let msg = format!("{program}: {}", wheat3dgs_core::text::escape_controls(line));
        if looks_unreachable(text) {
            SlurmError::Unreachable(msg)
        } else {
            SlurmError::Refused(msg)
        }
    }

    /// `sbatch --parsable [extra] SCRIPT`: the new job's id.
    pub fn submit(&self, script: &Path, extra: &[String]) -> Result<String, SlurmError> {
        let script = script.to_string_lossy();
        let mut args: Vec<&str> = vec!["--parsable"];
        args.extend(extra.iter().map(String::as_str));
        args.push(&script);
        let out = self.run("sbatch", &args)?;
        if !out.ok {
            return Err(Self::failed("sbatch", &out));
        }
        // `--parsable` prints `<id>` or `<id>;<cluster>`.
        let id = out.stdout.trim().split(';').next().unwrap_or("").to_string();
        if id.is_empty() || !id.bytes().all(|b| b.is_ascii_digit()) {
            return Err(SlurmError::Refused(format!("sbatch printed {:?}, not a job id", out.stdout.trim())));
        }
        Ok(id)
    }

    /// The state of job `id` (for an array, of its task `id_task`).
    pub fn state(&self, id: &str) -> Result<JobState, SlurmError> {
        // squeue lists pending and running jobs (and array tasks as `<id>_<task>`).
        let out = self.run("squeue", &["-h", "-j", id, "-o", "%T"])?;
        if out.ok {
            if let Some(line) = out.stdout.lines().map(str::trim).find(|l| !l.is_empty()) {
                return Ok(JobState::parse(line));
            }
        } else if looks_unreachable(&out.stderr) {
            return Err(Self::failed("squeue", &out));
        }
        // Finished: scontrol keeps it for MinJobAge.
        let out = self.run("scontrol", &["show", "job", "-o", id])?;
        if out.ok {
            if let Some(state) =
                out.stdout.split_whitespace().find_map(|w| w.strip_prefix("JobState=")).map(JobState::parse)
            {
                return Ok(state);
            }
        } else if looks_unreachable(&out.stderr) {
            return Err(Self::failed("scontrol", &out));
        }
        // Accounting, where the cluster has it.
        let out = self.run("sacct", &["-n", "-P", "-X", "-j", id, "-o", "State"])?;
        if out.ok {
            if let Some(line) = out.stdout.lines().map(str::trim).find(|l| !l.is_empty()) {
                return Ok(JobState::parse(line));
            }
        }
        Ok(JobState::Unknown)
    }

    /// The states of every task of array job `id`: (task index, state), for tasks Slurm still knows.
    pub fn array_states(&self, id: &str) -> Result<Vec<(u32, JobState)>, SlurmError> {
        let mut out_states = Vec::new();
        let out = self.run("squeue", &["-h", "-r", "-j", id, "-o", "%K %T"])?;
        if !out.ok && looks_unreachable(&out.stderr) {
            return Err(Self::failed("squeue", &out));
        }
        for line in out.stdout.lines() {
            let mut w = line.split_whitespace();
            if let (Some(k), Some(s)) = (w.next(), w.next()) {
                if let Ok(k) = k.parse::<u32>() {
                    out_states.push((k, JobState::parse(s)));
                }
            }
        }
        let out = self.run("scontrol", &["show", "job", "-o", id])?;
        if out.ok {
            for line in out.stdout.lines() {
                let task = line
                    .split_whitespace()
                    .find_map(|w| w.strip_prefix("ArrayTaskId="))
                    .and_then(|t| t.parse::<u32>().ok());
                let state = line.split_whitespace().find_map(|w| w.strip_prefix("JobState="));
                if let (Some(t), Some(s)) = (task, state) {
                    if !out_states.iter().any(|(k, _)| *k == t) {
                        out_states.push((t, JobState::parse(s)));
                    }
                }
            }
        } else if looks_unreachable(&out.stderr) {
            return Err(Self::failed("scontrol", &out));
        }
        out_states.sort_by_key(|(k, _)| *k);
        Ok(out_states)
    }

    /// `scancel ID`.
    pub fn cancel(&self, id: &str) -> Result<(), SlurmError> {
        let out = self.run("scancel", &[id])?;
        if out.ok {
            Ok(())
        } else {
            Err(Self::failed("scancel", &out))
        }
    }

    /// `squeue -h -j ID`: how many of job `ID`'s records (an array's pending tasks count as
    /// one) Slurm still lists as pending or running; 0 once it has ended.
    pub fn queue_of(&self, id: &str) -> Result<usize, SlurmError> {
        let out = self.run("squeue", &["-h", "-j", id, "-o", "%i"])?;
        if out.ok {
            Ok(out.stdout.lines().filter(|l| !l.trim().is_empty()).count())
        } else if out.stderr.to_ascii_lowercase().contains("invalid job id") {
            Ok(0)
        } else {
            Err(Self::failed("squeue", &out))
        }
    }

    /// `squeue -h`: how many jobs the cluster lists (reachable at all).
    pub fn queue_len(&self) -> Result<usize, SlurmError> {
        let out = self.run("squeue", &["-h", "-o", "%i"])?;
        if out.ok {
            Ok(out.stdout.lines().filter(|l| !l.trim().is_empty()).count())
        } else {
            Err(Self::failed("squeue", &out))
        }
    }

    /// `sinfo`: the partitions and node states (what `wheatd cluster check` prints).
    pub fn info(&self) -> Result<String, SlurmError> {
        let out = self.run("sinfo", &["-h", "-o", "%P %a %D %t"])?;
        if out.ok {
            Ok(out.stdout.trim().to_string())
        } else {
            Err(Self::failed("sinfo", &out))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn state_words_of_squeue_scontrol_and_sacct() {
        let cases = [
            ("PENDING", JobState::Pending, false),
            ("RUNNING", JobState::Running, false),
            ("COMPLETING", JobState::Completing, false),
            ("COMPLETED", JobState::Completed, true),
            ("CANCELLED by 0", JobState::Cancelled, true),
            ("CANCELLED+", JobState::Cancelled, true),
            ("TIMEOUT", JobState::Timeout, true),
            ("FAILED", JobState::Failed, true),
            ("OUT_OF_MEMORY", JobState::OutOfMemory, true),
            ("NODE_FAIL", JobState::NodeFail, true),
            ("PREEMPTED", JobState::OtherEnded("PREEMPTED".into()), true),
            ("", JobState::Unknown, true),
        ];
        for (word, state, terminal) in cases {
            assert_eq!(JobState::parse(word), state, "{word}");
            assert_eq!(state.is_terminal(), terminal, "{word}");
        }
    }

    #[test]
    fn unreachable_controller_is_told_from_a_refusal() {
        let down = Output {
            ok: false,
            stdout: String::new(),
            stderr: "sbatch: error: Batch job submission failed: Unable to contact slurm controller (connect failure)\n".into(),
        };
        assert_eq!(Slurm::failed("sbatch", &down).kind(), ErrorKind::Unreachable);
        let refused = Output {
            ok: false,
            stdout: String::new(),
            stderr: "sbatch: error: invalid partition specified: nope\nmore\n".into(),
        };
        let e = Slurm::failed("sbatch", &refused);
        assert_eq!(e.kind(), ErrorKind::Refused);
        assert_eq!(e.to_string(), "slurm refused: sbatch: sbatch: error: invalid partition specified: nope");
    }

    #[test]
    fn a_missing_client_is_unreachable_and_a_hung_one_times_out() {
        let s = Slurm::new(vec!["/nonexistent/ssh".into()], Duration::from_secs(5));
        assert_eq!(s.info().unwrap_err().kind(), ErrorKind::Unreachable);
        // `sh -c "sleep 600" sinfo ...` stands in for a login node that does not answer. Were it
        // not killed at the timeout, waiting for it would hang this test (no clock is asserted).
        let s = Slurm::new(vec!["sh".into(), "-c".into(), "sleep 600".into()], Duration::from_millis(200));
        let e = s.info().unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Unreachable, "{e}");
        assert!(e.to_string().contains("did not answer within"), "{e}");
    }
}
