//! Names the commit the station is built from (`git describe --tags --always`) for the
//! certificate's software line, as `STATION_GIT_DESCRIBE`; nothing when git or the
//! repository is absent (a source tarball), so the build never depends on it; and
//! rebuilds the crate when a migration changes (they are embedded).

use std::process::Command;

fn git(args: &[&str]) -> Option<String> {
    let out = Command::new("git").args(args).output().ok()?;
    out.status
        .success()
        .then(|| String::from_utf8_lossy(&out.stdout).trim().to_string())
        .filter(|s| !s.is_empty())
}

fn main() {
    println!("cargo:rerun-if-changed=build.rs");
    // `sqlx::migrate!` embeds the migrations: a new or changed one rebuilds the crate.
    println!("cargo:rerun-if-changed=../migrations");
    if let Some(dir) = git(&["rev-parse", "--absolute-git-dir"]) {
        // HEAD moves on checkout, logs/HEAD on every commit: rerun then.
        println!("cargo:rerun-if-changed={dir}/HEAD");
        println!("cargo:rerun-if-changed={dir}/logs/HEAD");
    }
    if let Some(describe) = git(&["describe", "--tags", "--always"]) {
        println!("cargo:rustc-env=STATION_GIT_DESCRIBE={describe}");
    }
}
