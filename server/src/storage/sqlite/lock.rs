//! One station per database (service-contract.md "One station per database"): an
//! exclusive OS lock (`flock`) on the database file itself, taken before anything
//! opens the database or the devices and held for the process's lifetime. The lock
//! belongs to the file (its inode), not to the path: the same database reached through
//! a symlink, a hard link or another spelling of its path is the same lock, so a
//! second station fails at once, naming the database and the holder's pid (read from
//! `/proc/locks`), and changes nothing. The kernel releases the lock when the holder
//! exits, however it exits (SIGKILL included), so nothing stale is ever left behind.
//!
//! SQLite locks the same file with POSIX `fcntl` locks, which are independent of
//! `flock` on Linux, but which the kernel drops when the process closes *any* file
//! descriptor of the file. So the descriptor opened here is never closed: it is kept in
//! a process-wide table keyed by (device, inode) for the process's life, and dropping
//! a [`DbLock`] only unlocks it (`LOCK_UN`), for a later station of the same process.

use std::collections::HashMap;
use std::os::fd::AsFd;
use std::os::unix::fs::MetadataExt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::{Mutex, OnceLock};

use anyhow::{Context, bail};
use nix::fcntl::FlockArg;
use sqlx::sqlite::SqliteConnectOptions;

/// (device, inode) of a database file.
type FileId = (u64, u64);

/// A database file this process opened for its lock, and whether a station holds it.
struct Kept {
    file: std::fs::File,
    held: bool,
}

/// Every database file this process has locked: never closed (see the module doc).
fn kept() -> &'static Mutex<HashMap<FileId, Kept>> {
    static KEPT: OnceLock<Mutex<HashMap<FileId, Kept>>> = OnceLock::new();
    KEPT.get_or_init(|| Mutex::new(HashMap::new()))
}

/// The held lock; dropping it releases it (the file stays open, unlocked).
#[derive(Debug)]
pub struct DbLock {
    path: PathBuf,
    id: FileId,
}

#[allow(deprecated)] // nix's `flock` is the plain call on a descriptor that is kept open.
fn flock(file: &std::fs::File, arg: FlockArg) -> nix::Result<()> {
    use std::os::fd::AsRawFd;
    nix::fcntl::flock(file.as_fd().as_raw_fd(), arg)
}

impl DbLock {
    /// Takes the lock of the database at `url` (`None` for an in-memory database, and
    /// for a lab database, where each station holds its id instead:
    /// `Store::hold_station`). Creates the database's directory and an empty database
    /// file if missing (SQLite takes an empty file as a new database).
    pub fn acquire(url: &str) -> anyhow::Result<Option<DbLock>> {
        if crate::storage::postgres::is_postgres_url(url) {
            return Ok(None);
        }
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

    /// Takes the lock of the database file `db` (following symlinks to the file).
    pub fn acquire_path(db: &Path) -> anyhow::Result<DbLock> {
        if let Some(dir) = db.parent()
            && !dir.as_os_str().is_empty()
        {
            std::fs::create_dir_all(dir)
                .with_context(|| format!("creating the database directory {}", dir.display()))?;
        }
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(db)
            .with_context(|| format!("opening the database file {}", db.display()))?;
        let meta = file
            .metadata()
            .with_context(|| format!("reading the database file {}", db.display()))?;
        let id = (meta.dev(), meta.ino());
        let in_use = |pid: Option<u32>| {
            let by = pid.map(|p| format!(" (pid {p})")).unwrap_or_default();
            anyhow::anyhow!(
                "the database {} is in use by another station{by}: the file is locked \
                 (the same file, whatever path or link reaches it); stop that station or \
                 give this one another --db",
                db.display()
            )
        };
        let mut table = kept().lock().unwrap_or_else(|e| e.into_inner());
        match table.get_mut(&id) {
            Some(k) => {
                // Another descriptor of a file this process has (had) a station on:
                // closing it would drop that station's SQLite locks, so it is left open.
                std::mem::forget(file);
                if k.held {
                    return Err(in_use(Some(std::process::id())));
                }
                // This process's own kept descriptor: lock it again.
                flock(&k.file, FlockArg::LockExclusiveNonblock).map_err(|e| match e {
                    nix::errno::Errno::EWOULDBLOCK => in_use(holder_pid(id)),
                    e => anyhow::anyhow!("locking the database file {}: {e}", db.display()),
                })?;
                k.held = true;
            }
            None => match flock(&file, FlockArg::LockExclusiveNonblock) {
                Ok(()) => {
                    table.insert(id, Kept { file, held: true });
                }
                Err(e) => {
                    // Refused: left open too (this process may have the file open in
                    // SQLite without a station, e.g. a tool reading it).
                    std::mem::forget(file);
                    if e == nix::errno::Errno::EWOULDBLOCK {
                        return Err(in_use(holder_pid(id)));
                    }
                    bail!("locking the database file {}: {e}", db.display());
                }
            },
        }
        Ok(DbLock {
            path: db.to_path_buf(),
            id,
        })
    }

    /// The database file's path as given.
    pub fn path(&self) -> &Path {
        &self.path
    }
}

impl Drop for DbLock {
    fn drop(&mut self) {
        let mut table = kept().lock().unwrap_or_else(|e| e.into_inner());
        if let Some(k) = table.get_mut(&self.id) {
            let _ = flock(&k.file, FlockArg::Unlock);
            k.held = false;
        }
    }
}

/// The pid holding a `flock` on the file (device, inode), from `/proc/locks`.
fn holder_pid((dev, ino): FileId) -> Option<u32> {
    let text = std::fs::read_to_string("/proc/locks").ok()?;
    // Linux's encoding of a device number (new_encode_dev is not what /proc/locks
    // prints: it prints MAJOR:MINOR in hex, as `%02x:%02x`).
    let major = ((dev >> 32) & 0xffff_f000) | ((dev >> 8) & 0xfff);
    let minor = ((dev >> 12) & 0xffff_ff00) | (dev & 0xff);
    let exact = format!("{major:02x}:{minor:02x}:{ino}");
    // `1: FLOCK  ADVISORY  WRITE 1234 08:01:5678 0 EOF` (waiters have a `->` column).
    let flocks: Vec<(String, u32)> = text
        .lines()
        .filter_map(|l| {
            let f: Vec<&str> = l.split_whitespace().filter(|x| *x != "->").collect();
            (f.get(1) == Some(&"FLOCK") && f.get(3) == Some(&"WRITE"))
                .then(|| Some((f.get(5)?.to_string(), f.get(4)?.parse().ok()?)))
                .flatten()
        })
        .collect();
    // The exact device; else the inode alone (a stacked file system such as overlayfs
    // shows the lower device there).
    let suffix = format!(":{ino}");
    flocks
        .iter()
        .find(|(f, _)| *f == exact)
        .or_else(|| flocks.iter().find(|(f, _)| f.ends_with(&suffix)))
        .map(|(_, pid)| *pid)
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
        // Nothing but the (empty) database file and its directory was created.
        let names: Vec<_> = std::fs::read_dir(dir.path().join("sub"))
            .unwrap()
            .map(|e| e.unwrap().file_name())
            .collect();
        assert_eq!(names, vec!["station.db"]);
        drop(first);
        DbLock::acquire(&url).unwrap().unwrap();
        assert!(DbLock::acquire("sqlite::memory:").unwrap().is_none());
    }

    #[test]
    fn a_symlink_or_hard_link_to_a_held_database_is_the_same_lock() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("station.db");
        let _first = DbLock::acquire_path(&db).unwrap();
        let sym = dir.path().join("via-symlink.db");
        std::os::unix::fs::symlink(&db, &sym).unwrap();
        let hard = dir.path().join("via-hardlink.db");
        std::fs::hard_link(&db, &hard).unwrap();
        let dotted = dir.path().join(".").join("station.db");
        for p in [&sym, &hard, &dotted] {
            let e = DbLock::acquire_path(p).unwrap_err().to_string();
            assert!(
                e.contains("in use by another station"),
                "{}: {e}",
                p.display()
            );
        }
    }

    #[test]
    fn the_holder_is_found_in_proc_locks() {
        let dir = tempfile::tempdir().unwrap();
        let db = dir.path().join("station.db");
        let _held = DbLock::acquire_path(&db).unwrap();
        let m = std::fs::metadata(&db).unwrap();
        assert_eq!(holder_pid((m.dev(), m.ino())), Some(std::process::id()));
    }
}
