//! `telemetry.csv`: written a row at a time (flushed, so a killed process leaves whole rows) and
//! read back by column name through serde.

use std::io::Write;
use std::path::{Path, PathBuf};

use crate::{cells, Cell, TelemetryRow};

/// Columns a telemetry file must have; the others may be absent (older files, other writers).
const REQUIRED: [&str; 7] = ["ob_id", "time_utc", "mode", "phase", "dx_arcsec", "dy_arcsec", "drot_mdeg"];

/// A CSV telemetry writer that flushes every row.
pub struct CsvWriter<W: Write> {
    out: W,
}

/// A field as the CSV has it: numbers with six decimals, none as an empty field; text with the
/// CSV's separators replaced.
fn field(cell: &Cell) -> String {
    match cell {
        Cell::F64(v) if v.is_finite() => format!("{v:.6}"),
        Cell::F64(_) => String::new(),
        Cell::U64(v) => v.to_string(),
        Cell::I64(v) => v.to_string(),
        Cell::Str(s) => s.replace([',', '\n'], ";"),
    }
}

impl<W: Write> CsvWriter<W> {
    /// Start a file (writes and flushes the header).
    pub fn new(mut out: W) -> std::io::Result<Self> {
        writeln!(out, "{}", TelemetryRow::columns().join(","))?;
        out.flush()?;
        Ok(CsvWriter { out })
    }

    /// Append (and flush) one row.
    pub fn write(&mut self, row: &TelemetryRow) -> std::io::Result<()> {
        let cells = cells(row).map_err(std::io::Error::other)?;
        let line: Vec<String> = cells.iter().map(|(_, c)| field(c)).collect();
        writeln!(self.out, "{}", line.join(","))?;
        self.out.flush()
    }
}

/// Why a telemetry file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// No header line.
    #[error("{path}: empty file")]
    Empty {
        /// The file.
        path: PathBuf,
    },
    /// A required column is missing.
    #[error("{path}: no column {column:?}")]
    MissingColumn {
        /// The file.
        path: PathBuf,
        /// The column.
        column: &'static str,
    },
    /// A line is malformed.
    #[error("{path} line {line}: {reason}")]
    Line {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: u64,
        /// What is wrong with it.
        reason: String,
    },
}

/// The rows of a telemetry file, each with its line number, and what was left out.
#[derive(Debug, Clone, Default)]
pub struct ReadOutcome {
    /// (line, row), in file order.
    pub rows: Vec<(u64, TelemetryRow)>,
    /// Lines left out, with the reason (only a last line cut short by a killed writer).
    pub warnings: Vec<String>,
}

/// Read a telemetry CSV by column name. A malformed line is an error naming the file and the
/// line. A last line cut short (no newline, too few fields: the writer was interrupted) is left
/// out with a warning, and the rows before it are kept.
pub fn read_csv(path: &Path) -> Result<ReadOutcome, ReadError> {
    let text = std::fs::read(path).map_err(|source| ReadError::Io { path: path.into(), source })?;
    parse_csv(&text, path)
}

/// [`read_csv`] on a file's bytes (`path` names it in errors).
pub fn parse_csv(text: &[u8], path: &Path) -> Result<ReadOutcome, ReadError> {
    let complete = text.ends_with(b"\n");
    let mut reader = csv::ReaderBuilder::new().flexible(true).trim(csv::Trim::All).has_headers(true).from_reader(text);
    let header = reader.headers().map_err(|e| ReadError::Line { path: path.into(), line: 1, reason: e.to_string() })?;
    if header.is_empty() || (header.len() == 1 && header[0].is_empty()) {
        return Err(ReadError::Empty { path: path.into() });
    }
    let header = header.clone();
    for column in REQUIRED {
        if !header.iter().any(|h| h == column) {
            return Err(ReadError::MissingColumn { path: path.into(), column });
        }
    }
    let mut out = ReadOutcome::default();
    let mut records = reader.records().peekable();
    while let Some(record) = records.next() {
        let record = record.map_err(|e| ReadError::Line {
            path: path.into(),
            line: e.position().map_or(0, |p| p.line()),
            reason: e.to_string(),
        })?;
        let line = record.position().map_or(0, |p| p.line());
        if record.len() == 1 && record[0].is_empty() {
            continue;
        }
        if record.len() < header.len() {
            let reason = format!("{} fields, the header has {}", record.len(), header.len());
            if !complete && records.peek().is_none() {
                out.warnings
                    .push(format!("{} line {line}: {reason}: the last line was cut short; left out", path.display()));
                break;
            }
            return Err(ReadError::Line { path: path.into(), line, reason: format!("{reason} (truncated?)") });
        }
        let row: TelemetryRow = record.deserialize(Some(&header)).map_err(|e| ReadError::Line {
            path: path.into(),
            line,
            reason: describe(&e, &header, &record),
        })?;
        out.rows.push((line, row));
    }
    Ok(out)
}

/// A serde error with the column it concerns. A number column's own parser cannot say which
/// column it parsed, so a failure without one is traced to the first number column that does
/// not parse.
fn describe(e: &csv::Error, header: &csv::StringRecord, record: &csv::StringRecord) -> String {
    match e.kind() {
        csv::ErrorKind::Deserialize { err, .. } => match err.field() {
            Some(i) => format!("column {}: {}", header.get(i as usize).unwrap_or("?"), err.kind()),
            None => {
                let blank = TelemetryRow::blank(0, crate::Mode::Lifu, crate::Phase::Acquisition);
                let numeric: Vec<&str> = cells(&blank)
                    .unwrap_or_default()
                    .into_iter()
                    .filter(|(_, c)| matches!(c, Cell::F64(_)))
                    .map(|(n, _)| n)
                    .collect();
                let bad = header
                    .iter()
                    .zip(record.iter())
                    .find(|(h, v)| numeric.contains(h) && !v.trim().is_empty() && v.trim().parse::<f64>().is_err());
                match bad {
                    Some((h, _)) => format!("column {h}: {}", err.kind()),
                    None => err.kind().to_string(),
                }
            }
        },
        _ => e.to_string(),
    }
}
