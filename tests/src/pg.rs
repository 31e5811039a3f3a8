//! A throwaway PostgreSQL cluster for the lab tests: `initdb` into a temporary
//! directory, `pg_ctl start` on a free loopback port with its socket in that directory,
//! trust authentication for the cluster's own user `postgres`; stopped (`pg_ctl stop
//! -m immediate`) and removed when dropped. As root (CI), the server runs as the system
//! user `postgres` (PostgreSQL refuses to run as root) through `runuser`.
//!
//! Debian's binaries are in `/usr/lib/postgresql/<version>/bin` (not on `PATH`);
//! `.ci/run` installs the `postgresql` package when `initdb` is missing. Where
//! PostgreSQL cannot start, [`PgCluster::start`] answers `None` with the reason printed
//! (a developer's machine without it), except under CI (`CI=true`), where it panics:
//! there a lab test never passes by skipping.

use std::path::PathBuf;
use std::process::Command;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail, ensure};

/// A running cluster; dropping it stops the server and removes its files.
pub struct PgCluster {
    bin: PathBuf,
    data: PathBuf,
    /// The loopback port the server listens on.
    pub port: u16,
    as_postgres: bool,
    /// `pg_ctl start`'s server options and log file.
    options: String,
    log: String,
    _dir: tempfile::TempDir,
}

impl PgCluster {
    /// Starts a cluster, or (outside CI) says why it cannot and answers `None`.
    pub fn start() -> Option<PgCluster> {
        match Self::try_start() {
            Ok(c) => Some(c),
            Err(e) if std::env::var("CI").is_ok_and(|v| v == "true") => {
                panic!("CI=true: PostgreSQL must start for the lab tests: {e:#}")
            }
            Err(e) => {
                eprintln!("SKIPPED: no PostgreSQL for the lab test ({e:#}); `.ci/run` installs it");
                None
            }
        }
    }

    /// `postgres://postgres@127.0.0.1:PORT/DB` (the database need not exist).
    pub fn url(&self, db: &str) -> String {
        format!("postgres://postgres@127.0.0.1:{}/{db}", self.port)
    }

    fn try_start() -> Result<PgCluster> {
        let bin = bin_dir()?;
        let as_postgres = is_root();
        let dir = tempfile::Builder::new().prefix("station-pg-").tempdir()?;
        let data = dir.path().join("data");
        if as_postgres {
            // The server's user must own its directory (and reach it through /tmp).
            let status = Command::new("chown")
                .args(["-R", "postgres:postgres"])
                .arg(dir.path())
                .status()
                .context("chown")?;
            ensure!(
                status.success(),
                "chown postgres {}: {status}",
                dir.path().display()
            );
        }
        let port = free_port()?;
        let sock = dir.path().display().to_string();
        let options = format!(
            "-c listen_addresses=127.0.0.1 -c port={port} -c unix_socket_directories={sock} \
             -c fsync=off -c max_connections=50"
        );
        let log = dir.path().join("server.log").display().to_string();
        let c = PgCluster {
            bin,
            data,
            port,
            as_postgres,
            options,
            log,
            _dir: dir,
        };
        c.run(
            "initdb",
            &[
                "-D",
                &c.data.display().to_string(),
                "-U",
                "postgres",
                "--auth=trust",
                "--no-sync",
                "-E",
                "UTF8",
            ],
        )?;
        c.start_server()?;
        Ok(c)
    }

    /// Starts the server on the cluster's data and port (again, after [`Self::stop`]).
    pub fn start_server(&self) -> Result<()> {
        let data = self.data.display().to_string();
        let args = [
            "-D",
            &data,
            "-o",
            &self.options,
            "-l",
            &self.log,
            "-w",
            "-t",
            "60",
            "start",
        ];
        self.run("pg_ctl", &args).with_context(|| {
            format!(
                "server log: {}",
                std::fs::read_to_string(&self.log).unwrap_or_default()
            )
        })?;
        self.wait_ready()
    }

    /// Stops the server as an outage would (`pg_ctl stop -m immediate`: every client's
    /// connection cut); the data stay for [`Self::start_server`].
    pub fn stop(&self) -> Result<()> {
        let data = self.data.display().to_string();
        self.run("pg_ctl", &["-D", &data, "-m", "immediate", "-w", "stop"])
    }

    /// Runs one of the cluster's programs (as `postgres` when root), failing with its
    /// output.
    fn run(&self, program: &str, args: &[&str]) -> Result<()> {
        let exe = self.bin.join(program);
        let mut cmd = if self.as_postgres {
            let mut c = Command::new("runuser");
            c.args(["-u", "postgres", "--"]).arg(&exe);
            c
        } else {
            Command::new(&exe)
        };
        let out = cmd
            .args(args)
            .current_dir("/")
            .output()
            .with_context(|| format!("running {}", exe.display()))?;
        if !out.status.success() {
            bail!(
                "{program} {args:?}: {}\n{}{}",
                out.status,
                String::from_utf8_lossy(&out.stdout),
                String::from_utf8_lossy(&out.stderr)
            );
        }
        Ok(())
    }

    /// Polls until the server accepts a TCP connection (bounded).
    fn wait_ready(&self) -> Result<()> {
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            if std::net::TcpStream::connect(("127.0.0.1", self.port)).is_ok() {
                return Ok(());
            }
            ensure!(
                Instant::now() < deadline,
                "PostgreSQL did not listen on port {} within 30 s",
                self.port
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }
}

impl Drop for PgCluster {
    fn drop(&mut self) {
        let data = self.data.display().to_string();
        let _ = self.run("pg_ctl", &["-D", &data, "-m", "immediate", "-w", "stop"]);
    }
}

/// The directory of `initdb` and `pg_ctl`: `PATH`'s, else Debian's newest version.
fn bin_dir() -> Result<PathBuf> {
    if let Some(dir) = std::env::var_os("PATH").and_then(|p| {
        std::env::split_paths(&p).find(|d| d.join("initdb").is_file() && d.join("pg_ctl").is_file())
    }) {
        return Ok(dir);
    }
    let mut versions: Vec<(u32, PathBuf)> = std::fs::read_dir("/usr/lib/postgresql")
        .context("no initdb on PATH and no /usr/lib/postgresql (Debian package postgresql)")?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let v = e.file_name().to_str()?.parse().ok()?;
            let bin = e.path().join("bin");
            bin.join("initdb").is_file().then_some((v, bin))
        })
        .collect();
    versions.sort();
    versions
        .pop()
        .map(|(_, bin)| bin)
        .context("no /usr/lib/postgresql/*/bin/initdb")
}

/// A loopback port nobody listens on now.
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// Whether this process runs as root (`Uid:` of `/proc/self/status`, effective id).
fn is_root() -> bool {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let line = s.lines().find(|l| l.starts_with("Uid:"))?.to_string();
            line.split_whitespace().nth(2).map(|uid| uid == "0")
        })
        .unwrap_or(false)
}
