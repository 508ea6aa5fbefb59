//! Helpers shared by the command-line tests.
#![allow(dead_code)]

use std::path::PathBuf;
use std::process::{Command, Output};

/// A fresh, empty temporary directory for one test.
pub fn tmpdir(name: &str) -> PathBuf {
    ag_testkit::scratch_dir(name)
}

/// The weave-ag binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_weave-ag"))
}

/// Run weave-ag with these arguments.
pub fn run(args: &[&str]) -> Output {
    bin().args(args).output().unwrap()
}
