//! One station per database (service-contract.md "One station per database"): an
//! exclusive OS lock (`flock`) on `<database>.lock` beside the database file, taken
//! before anything opens the database or the devices and held for the process's
//! lifetime. A second station on the same database fails at once, naming the path and
//! the holder's pid, and changes nothing. The kernel releases the lock when the holder
//! exits, however it exits (SIGKILL included), so a stale lock file never blocks.

use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{Context, bail};
use nix::fcntl::{Flock, FlockArg};
use sqlx::sqlite::SqliteConnectOptions;

/// The held lock; dropping it releases it.
#[derive(Debug)]
pub struct DbLock {
    path: PathBuf,
    _lock: Flock<std::fs::File>,
}

impl DbLock {
    /// Takes the lock of the database at `url` (`None` for an in-memory database).
    /// Creates the database's directory if missing (nothing else).
    pub fn acquire(url: &str) -> anyhow::Result<Option<DbLock>> {
        let options =
            SqliteConnectOptions::from_str(url).with_context(|| format!("database URL {url:?}"))?;
        let db = options.get_filename();
        let name = db.to_string_lossy();
        if name.is_empty()
            || name == ":memory:"
            || url.contains(":memory:")
            || url.contains("mode=memory")
        {
            return Ok(None);
        }
        Self::acquire_path(db).map(Some)
    }

    /// Takes the lock beside the database file `db`.
    pub fn acquire_path(db: &Path) -> anyhow::Result<DbLock> {
        if let Some(dir) = db.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the database directory {}", dir.display()))?;
        }
        let mut lock_name = db.as_os_str().to_owned();
        lock_name.push(".lock");
        let path = PathBuf::from(lock_name);
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening the database lock file {}", path.display()))?;
        let mut lock = match Flock::lock(file, FlockArg::LockExclusiveNonblock) {
            Ok(l) => l,
            Err((mut file, nix::errno::Errno::EWOULDBLOCK)) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                let by = if holder.is_empty() {
                    String::new()
                } else {
                    format!(" (pid {holder})")
                };
                bail!(
                    "the database {} is in use by another station{by}: it holds {}; \
                     stop that station or give this one another --db",
                    db.display(),
                    path.display()
                );
            }
            Err((_, e)) => {
                bail!("locking the database lock file {}: {e}", path.display());
            }
        };
        // Who holds it, for the next one to name.
        let _ = lock.set_len(0);
        let _ = lock.rewind();
        let _ = write!(lock, "{}", std::process::id());
        let _ = lock.flush();
        Ok(DbLock { path, _lock: lock })
    }

    /// The lock file's path.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_on_one_database_is_refused_naming_it() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/sub/station.db", dir.path().display());
        let first = DbLock::acquire(&url).unwrap().unwrap();
        let e = DbLock::acquire(&url).unwrap_err().to_string();
        assert!(e.contains("in use by another station"), "{e}");
        assert!(e.contains("station.db"), "{e}");
        assert!(e.contains(&format!("pid {}", std::process::id())), "{e}");
        // Nothing but the lock file (and its directory) was created.
        let names: Vec<_> = std::fs::read_dir(dir.path().join("sub"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec!["station.db.lock"]);
        drop(first);
        DbLock::acquire(&url).unwrap().unwrap();
        assert!(DbLock::acquire("sqlite::memory:").unwrap().is_none());
    }
}
