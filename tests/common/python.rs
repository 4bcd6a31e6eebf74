//! A Python interpreter with the `mcap` package for the end-to-end tests that check
//! recordings with the standard reader, provisioned by the tests themselves so that
//! `cargo test --workspace` passes on a machine with only the Rust toolchain and a bare
//! `python3`.
//!
//! [`mcap_python`] picks, in order:
//! 1. `$PAS_TEST_PYTHON` (`.ci/run` sets it to the virtual environment it creates): it must
//!    import `mcap.reader`, else the test fails;
//! 2. `python3` from `PATH` if it already imports `mcap.reader`;
//! 3. a virtual environment under the target directory (`target/pas-test-python/venv`),
//!    created on first use with `python3 -m venv` and `pip install mcap` (PyPI). It is built in
//!    a private temporary directory and renamed into place when complete, so test processes
//!    racing to create it never see a half-built one; within a process it is built once.
//!    If that fails it falls back to `pip install --target` (allowed on Pythons marked
//!    externally managed, which refuse a plain `pip install`) with `PYTHONPATH`.
//!
//! When none works the check is skipped with a message written straight to the terminal
//! (not captured by the test harness) — except under `CI=true`, where it fails.
#![allow(dead_code)]

use std::ffi::OsString;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::OnceLock;

/// The module the tests import.
const MODULE: &str = "mcap.reader";
/// What pip installs.
const PACKAGE: &str = "mcap>=1.1";

/// A Python that imports [`MODULE`].
#[derive(Clone, Debug)]
pub struct Python {
    exe: PathBuf,
    /// Extra `PYTHONPATH` (the `pip install --target` fallback).
    path: Option<PathBuf>,
    /// Where it came from, for messages.
    pub origin: String,
}

impl Python {
    /// A command running this interpreter.
    pub fn command(&self) -> Command {
        let mut c = Command::new(&self.exe);
        if let Some(p) = &self.path {
            let mut v = OsString::from(p);
            if let Some(old) = std::env::var_os("PYTHONPATH") {
                v.push(":");
                v.push(old);
            }
            c.env("PYTHONPATH", v);
        }
        c
    }

    fn imports_module(&self) -> bool {
        self.command()
            .args(["-c", &format!("import {MODULE}")])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false)
    }
}

/// True when running under CI (`CI` set to anything but `false`/`0`/empty).
pub fn under_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| !v.is_empty() && v != "false" && v != "0")
}

/// A Python with `mcap`, or `None` (after telling the terminal why) when none can be
/// provisioned; under CI a missing one panics instead. `what` names the check skipped.
pub fn mcap_python(what: &str) -> Option<Python> {
    static FOUND: OnceLock<Result<Python, String>> = OnceLock::new();
    match FOUND.get_or_init(find) {
        Ok(p) => Some(p.clone()),
        Err(why) => {
            assert!(
                !under_ci(),
                "CI is set, and no python with `{MODULE}` could be provisioned: {why}"
            );
            // Straight to the process's stderr: the harness captures only `eprintln!`.
            let _ = writeln!(
                std::io::stderr(),
                "SKIPPED {what}: no python with `{MODULE}` ({why}); set PAS_TEST_PYTHON to one"
            );
            None
        }
    }
}

fn find() -> Result<Python, String> {
    if let Some(exe) = std::env::var_os("PAS_TEST_PYTHON") {
        let p = Python {
            exe: exe.clone().into(),
            path: None,
            origin: format!("PAS_TEST_PYTHON={}", Path::new(&exe).display()),
        };
        assert!(
            p.imports_module(),
            "PAS_TEST_PYTHON={} does not import {MODULE}",
            p.exe.display()
        );
        return Ok(p);
    }
    let system = Python {
        exe: "python3".into(),
        path: None,
        origin: "python3 on PATH".into(),
    };
    if system.imports_module() {
        return Ok(system);
    }
    provision()
}

/// `<target>/pas-test-python/`, from `target/<profile>/deps/<this test>`.
fn home() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.ancestors()
        .nth(3)
        .expect("target/<profile>/deps/<test>")
        .join("pas-test-python")
}

/// Runs `cmd`; its stderr tail as the error.
fn run(cmd: &mut Command, what: &str) -> Result<(), String> {
    let out = cmd
        .stdin(Stdio::null())
        .output()
        .map_err(|e| format!("{what}: {e}"))?;
    if out.status.success() {
        return Ok(());
    }
    let err = String::from_utf8_lossy(&out.stderr);
    let tail: Vec<&str> = err.lines().rev().take(3).collect();
    Err(format!(
        "{what} failed ({}): {}",
        out.status,
        tail.into_iter().rev().collect::<Vec<_>>().join(" / ")
    ))
}

fn pip_install(python: &Path, extra: &[&std::ffi::OsStr]) -> Command {
    let mut c = Command::new(python);
    c.args([
        "-m",
        "pip",
        "install",
        "--quiet",
        "--disable-pip-version-check",
        "--no-input",
    ])
    .args(extra)
    .arg(PACKAGE);
    c
}

/// Builds `final_dir` in a temporary sibling with `build` and renames it into place; a
/// racing process that finished first wins (ours is removed).
fn build_atomically(
    final_dir: &Path,
    build: impl FnOnce(&Path) -> Result<(), String>,
) -> Result<(), String> {
    let parent = final_dir.parent().expect("a parent");
    std::fs::create_dir_all(parent).map_err(|e| format!("{}: {e}", parent.display()))?;
    let tmp = parent.join(format!(
        ".{}.tmp.{}",
        final_dir.file_name().unwrap().to_string_lossy(),
        std::process::id()
    ));
    let _ = std::fs::remove_dir_all(&tmp);
    let built = build(&tmp);
    if let Err(e) = built {
        let _ = std::fs::remove_dir_all(&tmp);
        return Err(e);
    }
    if std::fs::rename(&tmp, final_dir).is_err() {
        // Another process renamed its finished copy first (a non-empty directory cannot be
        // replaced): use that one.
        let _ = std::fs::remove_dir_all(&tmp);
        if !final_dir.exists() {
            return Err(format!("cannot move {} into place", tmp.display()));
        }
    }
    Ok(())
}

fn provision() -> Result<Python, String> {
    let home = home();
    let venv = home.join("venv");
    let venv_python = Python {
        exe: venv.join("bin").join("python"),
        path: None,
        origin: format!("virtual environment {}", venv.display()),
    };
    if venv_python.imports_module() {
        return Ok(venv_python);
    }
    let _ = std::fs::remove_dir_all(&venv); // broken or partial: rebuild
    let mut notice = std::io::stderr();
    let _ = writeln!(
        notice,
        "provisioning python `{PACKAGE}` for the tests in {} (once)",
        venv.display()
    );
    let venv_err = match build_atomically(&venv, |tmp| {
        run(
            Command::new("python3").args(["-m", "venv"]).arg(tmp),
            "python3 -m venv",
        )?;
        run(
            &mut pip_install(&tmp.join("bin").join("python"), &[]),
            "pip install in the venv",
        )
    }) {
        Ok(()) if venv_python.imports_module() => return Ok(venv_python),
        Ok(()) => format!("{} does not import {MODULE}", venv.display()),
        Err(e) => e,
    };
    // No venv module (or no ensurepip): install into a plain directory with python3's pip.
    let site = home.join("site");
    let site_python = Python {
        exe: "python3".into(),
        path: Some(site.clone()),
        origin: format!("python3 with PYTHONPATH={}", site.display()),
    };
    if site_python.imports_module() {
        return Ok(site_python);
    }
    let _ = std::fs::remove_dir_all(&site);
    let site_err = match build_atomically(&site, |tmp| {
        run(
            &mut pip_install(
                Path::new("python3"),
                &["--target".as_ref(), tmp.as_os_str()],
            ),
            "python3 -m pip install --target",
        )
    }) {
        Ok(()) if site_python.imports_module() => return Ok(site_python),
        Ok(()) => format!("{} does not provide {MODULE}", site.display()),
        Err(e) => e,
    };
    Err(format!("{venv_err}; {site_err}"))
}
