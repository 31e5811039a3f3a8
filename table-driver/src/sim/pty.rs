//! Pseudo-terminals for the simulator: one pty pair per device, the simulator serving
//! the master side, the station opening the slave path like any serial port.
//!
//! The slave is put in raw mode and kept open by the simulator as well, so that the
//! master does not read EIO between station connections; closing the master (dropping
//! the [`Pty`] and the task serving it) makes the station read EIO: a disconnect.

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

/// Creating a pty (or its symlink) failed.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Open(#[from] tokio_serial::Error),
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
