//! A real one-node Slurm for tests: `munged`, `slurmctld` and `slurmd` from Debian's packages
//! (`munge`, `slurmctld`, `slurmd`, `slurm-client`), each in the foreground as a child of the
//! test, on free loopback ports, with their own key, state and spool under a temp folder.
//! Clients find it through `SLURM_CONF` ([`SlurmCluster::conf`]). Dropping it cancels its jobs
//! and kills the three daemons. Every wait is bounded.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A free TCP port on 127.0.0.1 (bound, then released).
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

pub struct SlurmCluster {
    dir: tempfile::TempDir,
    children: Vec<Child>,
    pub node: String,
}

fn spawn(cmd: &mut Command, what: &str) -> Child {
    cmd.stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{what}: {e} (Debian packages munge slurmctld slurmd slurm-client)"))
}

impl SlurmCluster {
    pub fn start() -> SlurmCluster {
        // Short paths: munge's socket path must fit a sockaddr_un.
        let dir = tempfile::Builder::new().prefix("wslurm").tempdir_in("/tmp").unwrap();
        let d = dir.path();
        for sub in ["munge", "state", "spool", "log"] {
            std::fs::create_dir_all(d.join(sub)).unwrap();
        }
        let key: Vec<u8> = (0..1024u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
        let key_path = d.join("munge/munge.key");
        std::fs::write(&key_path, key).unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&key_path, std::fs::Permissions::from_mode(0o600)).unwrap();
        std::fs::set_permissions(d.join("munge"), std::fs::Permissions::from_mode(0o700)).unwrap();
        let socket = d.join("munge/sock");
        let mut children = Vec::new();
        children.push(spawn(
            Command::new("munged")
                .arg("-F")
                .arg("--force")
                .arg(format!("--socket={}", socket.display()))
                .arg(format!("--key-file={}", key_path.display()))
                .arg(format!("--pid-file={}", d.join("munge/pid").display()))
                .arg(format!("--log-file={}", d.join("log/munged.log").display()))
                .arg(format!("--seed-file={}", d.join("munge/seed").display())),
            "munged",
        ));
        let t = Instant::now();
        while !socket.exists() {
            assert!(t.elapsed() < Duration::from_secs(20), "munged did not start: {}", d.display());
            std::thread::sleep(Duration::from_millis(50));
        }
        let user = String::from_utf8(Command::new("id").arg("-un").output().unwrap().stdout).unwrap();
        let node = format!("wn{}", free_port());
        let conf = format!(
            "ClusterName=wheattest
SlurmctldHost=localhost(127.0.0.1)
SlurmctldPort={ctld}
SlurmdPort={slurmd}
AuthType=auth/munge
AuthInfo=socket={socket}
CredType=cred/munge
SlurmUser={user}
SlurmdUser={user}
StateSaveLocation={d}/state
SlurmdSpoolDir={d}/spool
SlurmctldPidFile={d}/slurmctld.pid
SlurmdPidFile={d}/slurmd.pid
SlurmctldLogFile={d}/log/slurmctld.log
SlurmdLogFile={d}/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/none
MpiDefault=none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
ReturnToService=2
MinJobAge=600
SlurmctldTimeout=30
SlurmdTimeout=60
NodeName={node} NodeHostname=localhost NodeAddr=127.0.0.1 CPUs={cpus} RealMemory=6000 State=UNKNOWN
PartitionName=wheat Nodes=ALL Default=YES MaxTime=60 State=UP
",
            ctld = free_port(),
            slurmd = free_port(),
            socket = socket.display(),
            user = user.trim(),
            d = d.display(),
            cpus = std::thread::available_parallelism().map_or(2, |n| n.get()),
        );
        std::fs::write(d.join("slurm.conf"), conf).unwrap();
        let conf_path = d.join("slurm.conf");
        children.push(spawn(Command::new("slurmctld").args(["-D", "-i", "-f"]).arg(&conf_path), "slurmctld"));
        children
            .push(spawn(Command::new("slurmd").args(["-D", "-N", &node, "-f"]).arg(&conf_path), "slurmd"));
        let cluster = SlurmCluster { dir, children, node };
        let t = Instant::now();
        loop {
            let out = cluster.client("sinfo").args(["-h", "-o", "%t"]).output().unwrap();
            let state = String::from_utf8_lossy(&out.stdout).trim().to_string();
            if out.status.success() && state == "idle" {
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(60),
                "slurm did not come up (node {state:?}): see {}",
                cluster.dir.path().join("log").display()
            );
            std::thread::sleep(Duration::from_millis(200));
        }
        cluster
    }

    /// The `SLURM_CONF` clients need.
    pub fn conf(&self) -> PathBuf {
        self.dir.path().join("slurm.conf")
    }

    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// A Slurm client command (`sbatch`, `squeue`, `scancel`...) of this cluster.
    pub fn client(&self, program: &str) -> Command {
        let mut c = Command::new(program);
        c.env("SLURM_CONF", self.conf()).stdin(Stdio::null());
        c
    }

    /// `scontrol show job -o ID`'s `JobState`.
    pub fn job_state(&self, id: &str) -> String {
        let out = self.client("scontrol").args(["show", "job", "-o", id]).output().unwrap();
        String::from_utf8_lossy(&out.stdout)
            .split_whitespace()
            .find_map(|w| w.strip_prefix("JobState="))
            .unwrap_or("")
            .to_string()
    }

    pub fn scancel(&self, id: &str) {
        assert!(self.client("scancel").arg(id).status().unwrap().success(), "scancel {id}");
    }
}

impl Drop for SlurmCluster {
    fn drop(&mut self) {
        // Jobs first (their steps are children of slurmd), then the daemons, newest first.
        let _ = self.client("scancel").args(["-p", "wheat"]).status();
        std::thread::sleep(Duration::from_millis(500));
        for c in self.children.iter_mut().rev() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}
