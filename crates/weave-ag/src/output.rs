//! Output files that appear whole or not at all: written to a temporary sibling, renamed into
//! place on success, removed on failure.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};

/// A file being written; it becomes visible at its final path only on [`AtomicFile::commit`].
pub struct AtomicFile {
    tmp: PathBuf,
    target: PathBuf,
    writer: Option<BufWriter<File>>,
}

/// An output path must not be a directory (else the temporary file is left behind when the
/// rename fails).
fn not_a_directory(target: &Path) -> Result<()> {
    if target.is_dir() {
        anyhow::bail!("output path {} is a directory", target.display());
    }
    Ok(())
}

/// A temporary sibling for a file a library writes by path (a PNG from plotters): renamed into
/// place by [`TempPath::persist`], removed if dropped before.
pub struct TempPath {
    tmp: PathBuf,
    target: PathBuf,
    kept: bool,
}

impl TempPath {
    /// The temporary path for the PNG `target` (refused when `target` is a directory).
    pub fn for_png(target: &Path) -> Result<TempPath> {
        not_a_directory(target)?;
        Ok(TempPath { tmp: target.with_extension("partial.png"), target: target.to_path_buf(), kept: false })
    }

    /// Move it into place.
    pub fn persist(mut self) -> Result<()> {
        std::fs::rename(&self.tmp, &self.target).with_context(|| format!("writing {}", self.target.display()))?;
        self.kept = true;
        Ok(())
    }
}

impl AsRef<Path> for TempPath {
    fn as_ref(&self) -> &Path {
        &self.tmp
    }
}

impl std::ops::Deref for TempPath {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.tmp
    }
}

impl Drop for TempPath {
    fn drop(&mut self) {
        if !self.kept {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl AtomicFile {
    /// Start writing `target` (its directory must exist; it must not be a directory).
    pub fn create(target: &Path) -> Result<Self> {
        not_a_directory(target)?;
        let name = target.file_name().with_context(|| format!("output path {} has no file name", target.display()))?;
        let tmp = target.with_file_name(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id()));
        let file = File::create(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
        Ok(AtomicFile { tmp, target: target.to_path_buf(), writer: Some(BufWriter::new(file)) })
    }

    /// The writer.
    pub fn writer(&mut self) -> &mut BufWriter<File> {
        self.writer.as_mut().expect("writer present until commit")
    }

    /// Flush, sync and move into place (the temporary file removed if any of it fails).
    pub fn commit(mut self) -> Result<()> {
        let mut w = self.writer.take().expect("writer present until commit");
        let written = w
            .flush()
            .and_then(|_| w.get_ref().sync_all())
            .with_context(|| format!("writing {}", self.target.display()));
        if written.is_err() {
            drop(w);
            let _ = std::fs::remove_file(&self.tmp);
            return written;
        }
        drop(w);
        let moved = std::fs::rename(&self.tmp, &self.target)
            .with_context(|| format!("moving {} to {}", self.tmp.display(), self.target.display()));
        if moved.is_err() {
            let _ = std::fs::remove_file(&self.tmp);
        }
        moved
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if self.writer.is_some() {
            self.writer = None;
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// Print a line to standard output; a closed pipe (`weave-ag ... | head`) is not an error.
pub fn print_line(text: &str) -> Result<()> {
    use std::io::Write;
    let mut out = std::io::stdout().lock();
    match writeln!(out, "{text}").and_then(|_| out.flush()) {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e.into()),
        _ => Ok(()),
    }
}

/// A secret from a file named by option `flag` (trimmed): none when no file is given, an error
/// naming the option when the file cannot be read or is empty.
pub fn read_token(flag: &str, path: Option<&Path>) -> Result<Option<String>> {
    let Some(p) = path else { return Ok(None) };
    let t = std::fs::read_to_string(p).with_context(|| format!("{flag} {}", p.display()))?;
    let t = t.trim().to_string();
    if t.is_empty() {
        anyhow::bail!("{flag} {}: the file is empty", p.display());
    }
    Ok(Some(t))
}
