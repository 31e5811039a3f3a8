//! Real file systems for the storage-fault tests: a size-limited tmpfs, a read-only bind
//! mount, and filling one to the last byte. Mounting needs root (CI runs as root); where
//! the mount is refused the helper says `SKIPPED: …` and returns `None`.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

/// A mounted file system, unmounted (lazily) when dropped.
pub struct Mount {
    path: PathBuf,
}

impl Mount {
    /// A tmpfs of `size` (`mount -o size=`, e.g. `64m`) at `at`.
    pub fn tmpfs(at: &Path, size: &str) -> Option<Mount> {
        std::fs::create_dir_all(at).unwrap();
        let out = Command::new("mount")
            .args(["-t", "tmpfs", "-o", &format!("size={size}"), "tmpfs"])
            .arg(at)
            .output();
        match out {
            Ok(o) if o.status.success() => Some(Mount {
                path: at.to_path_buf(),
            }),
            Ok(o) => {
                eprintln!(
                    "SKIPPED: cannot mount a tmpfs at {} ({}); this test needs root",
                    at.display(),
                    String::from_utf8_lossy(&o.stderr).trim()
                );
                None
            }
            Err(e) => {
                eprintln!("SKIPPED: cannot run mount ({e}); this test needs root");
                None
            }
        }
    }

    /// A read-only bind mount of `src` at `at`.
    pub fn read_only_bind(src: &Path, at: &Path) -> Option<Mount> {
        std::fs::create_dir_all(at).unwrap();
        let ok = |args: &[&str]| {
            Command::new("mount")
                .args(args)
                .output()
                .map(|o| o.status.success())
                .unwrap_or(false)
        };
        let (s, a) = (src.to_str().unwrap(), at.to_str().unwrap());
        if !ok(&["--bind", s, a]) {
            eprintln!("SKIPPED: cannot bind-mount {s}; this test needs root");
            return None;
        }
        let m = Mount {
            path: at.to_path_buf(),
        };
        if !ok(&["-o", "remount,bind,ro", a]) {
            eprintln!("SKIPPED: cannot remount {a} read-only");
            return None;
        }
        Some(m)
    }
}

impl Drop for Mount {
    fn drop(&mut self) {
        let _ = Command::new("umount").arg("-l").arg(&self.path).status();
    }
}

/// Writes `path` until its file system is full; returns the bytes written.
pub fn fill(path: &Path) -> u64 {
    let mut f = std::fs::File::create(path).unwrap();
    let chunk = vec![0xA5u8; 1 << 20];
    let mut written = 0u64;
    while let Ok(n) = f.write(&chunk) {
        if n == 0 {
            break;
        }
        written += n as u64;
    }
    // Whatever is left below a MiB, to the last 64 bytes.
    let small = [0u8; 64];
    while let Ok(n) = f.write(&small) {
        if n == 0 {
            break;
        }
        written += n as u64;
    }
    let _ = f.sync_all();
    written
}
