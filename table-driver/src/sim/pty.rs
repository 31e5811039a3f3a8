//! Pseudo-terminals for the simulator: one pty pair per device, the simulator serving
//! the master side, the station opening the slave path like any serial port.
//!
//! The slave is put in raw mode and kept open by the simulator as well, so that the
//! master does not read EIO between station connections; closing the master (dropping
//! the [`Pty`] and the task serving it) makes the station read EIO: a disconnect.
//! While no station reads the IMU pty its buffer fills and the simulated clock waits
//! (at any speed): the world resumes when a reader appears, never loses a frame.

use std::path::{Path, PathBuf};

use tokio_serial::SerialStream;

/// A pty pair: the master for the simulator, the slave path for the station.
#[derive(Debug)]
pub struct Pty {
    master: Option<SerialStream>,
    _slave: SerialStream,
    path: PathBuf,
    link: Option<PathBuf>,
}

fn set_cloexec(port: &SerialStream) -> Result<(), PtyError> {
    use nix::fcntl::{FcntlArg, FdFlag, fcntl};
    use std::os::fd::{AsRawFd, BorrowedFd};
    // SAFETY: the fd belongs to `port`, which outlives this call.
    let fd = unsafe { BorrowedFd::borrow_raw(port.as_raw_fd()) };
    fcntl(fd, FcntlArg::F_SETFD(FdFlag::FD_CLOEXEC))
        .map(|_| ())
        .map_err(|e| PtyError::Cloexec(e.into()))
}

/// Creating a pty (or its symlink) failed.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Open(#[from] tokio_serial::Error),
    #[error("cannot set close-on-exec on a pseudo-terminal: {0}")]
    Cloexec(std::io::Error),
    #[error("pseudo-terminal has no slave path")]
    NoPath,
    #[error("cannot symlink {link} -> {target}: {source}")]
    Link {
        link: String,
        target: String,
        #[source]
        source: std::io::Error,
    },
}

impl Pty {
    /// Opens a raw pty pair; with `link`, also makes `link` a symlink to the slave (an
    /// existing symlink there is replaced; any other file is an error).
    pub fn open(link: Option<&Path>) -> Result<Pty, PtyError> {
        let (master, slave) = SerialStream::pair()?;
        // serialport opens the pair without O_CLOEXEC: a child process (a station
        // spawning anything) would inherit the master and keep the line alive after we
        // close it.
        set_cloexec(&master)?;
        set_cloexec(&slave)?;
        let path = PathBuf::from(tokio_serial::SerialPort::name(&slave).ok_or(PtyError::NoPath)?);
        let link = match link {
            None => None,
            Some(l) => {
                let link_err = |source| PtyError::Link {
                    link: l.display().to_string(),
                    target: path.display().to_string(),
                    source,
                };
                if std::fs::symlink_metadata(l).is_ok_and(|m| m.file_type().is_symlink()) {
                    std::fs::remove_file(l).map_err(link_err)?;
                }
                std::os::unix::fs::symlink(&path, l).map_err(link_err)?;
                Some(l.to_path_buf())
            }
        };
        Ok(Pty {
            master: Some(master),
            _slave: slave,
            path,
            link,
        })
    }

    /// The slave device path (e.g. `/dev/pts/5`).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The symlink, if one was made.
    pub fn link(&self) -> Option<&Path> {
        self.link.as_deref()
    }

    /// The master side, for the simulator to serve (once).
    ///
    /// # Panics
    /// If taken twice.
    pub fn take_master(&mut self) -> SerialStream {
        self.master.take().expect("Pty::take_master called twice")
    }
}

impl Drop for Pty {
    fn drop(&mut self) {
        if let Some(l) = &self.link
            && std::fs::read_link(l).is_ok_and(|t| t == self.path)
        {
            let _ = std::fs::remove_file(l);
        }
    }
}

/// A simulator served over two ptys (see [`spawn_on_ptys`]). Dropping it stops the
/// simulator and closes the masters: a station on the slaves reads EIO.
#[derive(Debug)]
pub struct PtySim {
    /// Slave path of the table controller line (with `--tcp`: empty).
    pub table_path: PathBuf,
    /// The table controller's TCP address, when it listens on TCP instead of a pty.
    pub table_tcp: Option<std::net::SocketAddr>,
    /// Slave path of the IMU line.
    pub imu_path: PathBuf,
    pub truth: super::SimTruth,
    pub faults: super::FaultHandle,
    pub monitor: super::SimMonitor,
    pub imu_config: crate::imu::ImuConfig,
    tasks: super::SimTasks,
    _ptys: (Option<Pty>, Pty),
}

impl PtySim {
    /// Stops the simulator now (the masters close once the tasks are dropped).
    pub fn abort(&self) {
        self.tasks.abort();
    }
}

impl Drop for PtySim {
    fn drop(&mut self) {
        self.tasks.abort();
    }
}

/// Starts a simulator on two new ptys (table, IMU), optionally symlinked at the given
/// paths. Must be called inside a tokio runtime.
pub fn spawn_on_ptys(
    cfg: super::SimConfig,
    table_link: Option<&Path>,
    imu_link: Option<&Path>,
) -> Result<PtySim, SpawnError> {
    spawn_with(cfg, TableLink::Pty(table_link), imu_link)
}

/// Where the simulated controller listens.
#[derive(Debug)]
pub enum TableLink<'a> {
    /// A new pty (optionally symlinked here).
    Pty(Option<&'a Path>),
    /// TCP connections on this listener, one at a time (the Acutrol3000's link).
    Tcp(std::net::TcpListener),
}

/// [`spawn_on_ptys`] with the controller on a pty or on TCP; the IMU on a pty.
pub fn spawn_with(
    cfg: super::SimConfig,
    table: TableLink<'_>,
    imu_link: Option<&Path>,
) -> Result<PtySim, SpawnError> {
    let sim = super::Simulator::new(cfg)?;
    let (mut table_pty, listener) = match table {
        TableLink::Pty(link) => (Some(Pty::open(link)?), None),
        TableLink::Tcp(l) => (None, Some(l)),
    };
    let table_tcp = match &listener {
        Some(l) => Some(l.local_addr().map_err(SpawnError::Tcp)?),
        None => None,
    };
    let mut imu_pty = Pty::open(imu_link)?;
    let truth = sim.truth().clone();
    let faults = sim.faults();
    let monitor = sim.monitor();
    let imu_config = sim.config().imu_config();
    let (imu_loop, server) = sim.into_parts();
    let imu_master = imu_pty.take_master();
    let imu = tokio::spawn(async move {
        if let Err(e) = imu_loop.run(imu_master).await {
            tracing::warn!(error = %e, "sim IMU pty write failed; IMU stream stopped");
        }
    });
    let table = match (&mut table_pty, listener) {
        (_, Some(l)) => {
            l.set_nonblocking(true).map_err(SpawnError::Tcp)?;
            let l = tokio::net::TcpListener::from_std(l).map_err(SpawnError::Tcp)?;
            tokio::spawn(super::serve_tcp(server, l))
        }
        (Some(pty), None) => {
            let table_master = pty.take_master();
            tokio::spawn(async move {
                let end = server.serve(table_master).await;
                tracing::info!(?end, "sim table pty link ended");
            })
        }
        (None, None) => unreachable!("a table link"),
    };
    Ok(PtySim {
        table_tcp,
        table_path: table_pty
            .as_ref()
            .map(|p| p.path().to_path_buf())
            .unwrap_or_default(),
        imu_path: imu_pty.path().to_path_buf(),
        truth,
        faults,
        monitor,
        imu_config,
        tasks: super::SimTasks { imu, table },
        _ptys: (table_pty, imu_pty),
    })
}

/// Starting the pty simulator failed.
#[derive(Debug, thiserror::Error)]
pub enum SpawnError {
    #[error(transparent)]
    Config(#[from] super::SimConfigError),
    #[error(transparent)]
    Pty(#[from] PtyError),
    #[error("table TCP listener: {0}")]
    Tcp(std::io::Error),
}
