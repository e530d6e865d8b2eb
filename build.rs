//! Records the commit checked out when the kernel was built (`scara_fault._core.BUILD`,
//! shown by `scara-fault --version` beside the native module's sha256, which names the
//! build exactly): `git rev-parse --short=12 HEAD`, or "unknown" outside a git checkout
//! (a build from an sdist). Uncommitted changes are not recorded; the sha256 tells.

use std::path::Path;
use std::process::Command;

fn main() {
    let described = Command::new("git")
        .args(["rev-parse", "--short=12", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .and_then(|o| String::from_utf8(o.stdout).ok())
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .unwrap_or_else(|| "unknown".into());
    println!("cargo:rustc-env=SCARA_FAULT_BUILD={described}");
    // Rebuild the record when the checked-out commit moves.
    let head = Path::new(".git/HEAD");
    if head.is_file() {
        println!("cargo:rerun-if-changed=.git/HEAD");
        if let Ok(text) = std::fs::read_to_string(head) {
            if let Some(r) = text.strip_prefix("ref: ") {
                println!("cargo:rerun-if-changed=.git/{}", r.trim());
            }
        }
    }
}
