//! Cross-crate integration tests; the tests themselves are in `tests/tests/`. This library holds
//! what they share for running the real binaries as separate processes.
//!
//! The binaries are the ones `cargo test --workspace` builds (`target/<profile>/rsu` and
//! `hil-sim`, beside the test executables' `deps/` folder); `RSU_BIN` / `HIL_SIM_BIN` override.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use weights::Role;

/// The path of a workspace binary.
pub fn bin(name: &str) -> PathBuf {
    let var = format!("{}_BIN", name.to_uppercase().replace('-', "_"));
    if let Some(p) = std::env::var_os(&var) {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().expect("the test's own path");
    let deps = exe.parent().expect("deps/");
    let dir = deps.parent().expect("target/<profile>/");
    let p = dir.join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.is_file(),
        "{} is missing: run the tests with `cargo test --workspace` (which builds it), or set {var}",
        p.display()
    );
    p
}

/// A fresh scratch directory under the target folder.
pub fn scratch(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test's own path");
    let d = exe
        .parent()
        .and_then(Path::parent)
        .expect("target/<profile>/")
        .join("test-scratch")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("scratch directory");
    d
}

/// A service prefix no other test (or run) uses.
pub fn prefix(name: &str) -> String {
    format!("rsu-test/{name}-{}", std::process::id())
}

/// Writes seeded random policies into `dir`.
pub fn random_policies(dir: &Path) {
    let arch = runtime::policy::Architecture::default();
    let files = Role::ALL.map(|role| runtime::policy::random_weights(role, 1, &arch));
    runtime::policy::write_dir(dir, &files).unwrap();
}

/// Writes policies that always command `accel` with the steering held.
pub fn constant_policies(dir: &Path, accel: f32) {
    let arch = runtime::policy::Architecture::default();
    let files =
        Role::ALL.map(|role| runtime::policy::constant_weights(role, &arch, accel, 0.0).unwrap());
    runtime::policy::write_dir(dir, &files).unwrap();
}

/// Runs a command to its end; panics with its stderr if it fails. Returns stdout.
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("start the command");
    assert!(
        out.status.success(),
        "{cmd:?} failed with {}:\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("UTF-8 output")
}

/// The last line of `text` that parses as a JSON object.
pub fn last_json(text: &str) -> serde_json::Value {
    text.lines()
        .rev()
        .find_map(|l| {
            serde_json::from_str::<serde_json::Value>(l)
                .ok()
                .filter(|v| v.is_object())
        })
        .unwrap_or_else(|| panic!("no JSON object in:\n{text}"))
}

/// `rsu serve` started by a test, stopped with SIGTERM (or killed) when dropped.
pub struct Rsu {
    /// The process.
    pub child: Child,
    /// Its stats file.
    pub stats: PathBuf,
}

impl Rsu {
    /// Starts `rsu serve` on `map` (a map file) with `weights` under `prefix`, plus `extra`.
    pub fn start(dir: &Path, prefix: &str, weights: &Path, map: &Path, extra: &[&str]) -> Rsu {
        let stats = dir.join("rsu-stats.json");
        let child = Command::new(bin("rsu"))
            .arg("serve")
            .arg("--weights")
            .arg(weights)
            .arg("--map")
            .arg(map)
            .args(["--service", prefix, "--stats-file"])
            .arg(&stats)
            .args(extra)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .expect("start rsu serve");
        Rsu { child, stats }
    }

    /// The newest stats file contents, once present.
    pub fn stats(&self) -> Option<serde_json::Value> {
        let text = std::fs::read_to_string(&self.stats).ok()?;
        serde_json::from_str(&text).ok()
    }

    /// Waits up to `timeout` for the stats file to satisfy `ok`.
    pub fn wait_stats(
        &self,
        timeout: Duration,
        ok: impl Fn(&serde_json::Value) -> bool,
    ) -> serde_json::Value {
        let end = Instant::now() + timeout;
        loop {
            if let Some(s) = self.stats().filter(|s| ok(s)) {
                return s;
            }
            assert!(
                Instant::now() < end,
                "stats never got there; last: {:?}",
                self.stats()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Whether the process is still running.
    pub fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// SIGTERM, wait, and every JSON line it printed (the last is the final telemetry).
    pub fn stop(mut self) -> Vec<serde_json::Value> {
        use std::io::Read;
        runtime::os::terminate(self.child.id()).expect("SIGTERM");
        let end = Instant::now() + Duration::from_secs(10);
        let status = loop {
            if let Some(s) = self.child.try_wait().expect("wait for rsu") {
                break s;
            }
            assert!(
                Instant::now() < end,
                "rsu serve did not stop within 10 s of SIGTERM"
            );
            std::thread::sleep(Duration::from_millis(10));
        };
        assert!(status.success(), "rsu serve exited with {status}");
        let mut out = String::new();
        self.child
            .stdout
            .take()
            .unwrap()
            .read_to_string(&mut out)
            .unwrap();
        let lines: Vec<serde_json::Value> = out
            .lines()
            .filter_map(|l| serde_json::from_str(l).ok())
            .collect();
        assert!(!lines.is_empty(), "no telemetry printed:\n{out}");
        lines
    }
}

impl Drop for Rsu {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `hil-sim` with arguments.
pub fn hil_sim(args: &[&str]) -> Command {
    let mut c = Command::new(bin("hil-sim"));
    c.args(args);
    c
}
