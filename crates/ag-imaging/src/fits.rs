//! FITS: primary images and binary-table extensions, read and written without external
//! libraries (the format is 2880-byte blocks of 80-character cards followed by big-endian data).
//!
//! Reading never panics: truncated files, missing or malformed keywords, unsupported BITPIX and
//! sizes that do not add up are all [`FitsError`]s that name the problem.

use std::fmt::Write as _;

use thiserror::Error;

const BLOCK: usize = 2880;
const CARD: usize = 80;
/// Refuse absurd sizes before allocating (a corrupt NAXISn must not exhaust memory).
const MAX_PIXELS: usize = 1 << 28;

/// FITS problems, each naming what is wrong.
#[derive(Debug, Error, Clone, PartialEq)]
#[non_exhaustive]
pub enum FitsError {
    /// Fewer bytes than the header or data need.
    #[error("truncated FITS: {0}")]
    Truncated(String),
    /// A required keyword is absent.
    #[error("missing keyword {0}")]
    MissingKeyword(String),
    /// A keyword whose value has the wrong type or is out of range.
    #[error("keyword {key}: {reason}")]
    BadKeyword {
        /// The keyword.
        key: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Something the reader does not support (names it).
    #[error("unsupported FITS: {0}")]
    Unsupported(String),
    /// Not FITS at all.
    #[error("not a FITS file: {0}")]
    NotFits(String),
    /// The file could not be read.
    #[error("reading: {0}")]
    Io(String),
}

/// Most header blocks read before a file is refused (2.9 MB of cards: no AG frame has more).
pub const MAX_HEADER_BLOCKS: usize = 1000;

/// Read a file's primary header only, block by block: a file that is not FITS is refused on
/// its first block, one without END after [`MAX_HEADER_BLOCKS`], and the pixels are never read.
/// Returns the header blocks and the file's size.
fn read_header_blocks(path: &std::path::Path) -> Result<(Vec<u8>, u64), FitsError> {
    use std::io::Read;
    let io = |e: std::io::Error| FitsError::Io(e.to_string());
    let meta = std::fs::metadata(path).map_err(io)?;
    if !meta.is_file() {
        return Err(FitsError::NotFits("not a regular file".into()));
    }
    let mut f = std::fs::File::open(path).map_err(io)?;
    let mut head = Vec::new();
    let mut block = [0u8; BLOCK];
    for k in 0..MAX_HEADER_BLOCKS {
        if let Err(e) = f.read_exact(&mut block) {
            return Err(if e.kind() == std::io::ErrorKind::UnexpectedEof {
                FitsError::Truncated(format!("{} bytes, the header has no END card", meta.len()))
            } else {
                io(e)
            });
        }
        if k == 0 && &block[..9] != b"SIMPLE  =" {
            return Err(FitsError::NotFits("the first card is not SIMPLE".into()));
        }
        head.extend_from_slice(&block);
        if block.chunks(CARD).any(|c| &c[..8] == b"END     ") {
            return Ok((head, meta.len()));
        }
    }
    Err(FitsError::Unsupported(format!("no END card in the first {MAX_HEADER_BLOCKS} header blocks")))
}

/// The primary header of a FITS file, read without its data.
pub fn read_header_file(path: &std::path::Path) -> Result<Header, FitsError> {
    let (head, _) = read_header_blocks(path)?;
    Ok(read_header(&head, 0)?.0)
}

/// The primary image of a FITS file: the header first (refused before any pixel is read when it
/// is not FITS, too large, or the file too short for the data it declares), then exactly the
/// bytes the image needs.
pub fn read_image_file(path: &std::path::Path) -> Result<Image, FitsError> {
    use std::io::{Read, Seek};
    let (head, size) = read_header_blocks(path)?;
    let (header, start) = read_header(&head, 0)?;
    let int = |k: &str| int_key(&header, k);
    let (nx, ny, bitpix) = (int("NAXIS1")?, int("NAXIS2")?, int("BITPIX")?);
    let width = (bitpix.unsigned_abs() / 8).max(1);
    let n = (nx.max(0) as u64).checked_mul(ny.max(0) as u64).filter(|n| *n <= MAX_PIXELS as u64).ok_or_else(|| {
        FitsError::Unsupported(format!("image of {nx} x {ny} pixels is too large (at most {MAX_PIXELS})"))
    })?;
    let need = start as u64 + n * width;
    if size < need {
        return Err(FitsError::Truncated(format!(
            "the header declares {need} bytes of header and data, the file has {size}"
        )));
    }
    let mut f = std::fs::File::open(path).map_err(|e| FitsError::Io(e.to_string()))?;
    f.seek(std::io::SeekFrom::Start(0)).map_err(|e| FitsError::Io(e.to_string()))?;
    let mut bytes = Vec::with_capacity(need as usize);
    f.take(need).read_to_end(&mut bytes).map_err(|e| FitsError::Io(e.to_string()))?;
    // The image needs its data padded to a whole block only on disk; the parser wants a block.
    if bytes.len() < BLOCK {
        bytes.resize(BLOCK, 0);
    }
    read_image(&bytes)
}

/// A header value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// T or F.
    Logical(bool),
    /// An integer.
    Int(i64),
    /// A real number.
    Float(f64),
    /// A character string.
    Str(String),
}

impl Value {
    /// As a number, if it is one.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            _ => None,
        }
    }

    /// As a string, if it is one.
    pub fn as_str(&self) -> Option<&str> {
        match self {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }
}

/// An ordered FITS header (keywords as written, COMMENT/HISTORY kept as text).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Header {
    cards: Vec<(String, Option<Value>, String)>,
}

impl Header {
    /// An empty header.
    pub fn new() -> Self {
        Header::default()
    }

    /// Set (replace or append) a keyword.
    pub fn set(&mut self, key: &str, value: Value, comment: &str) {
        let key = key.to_ascii_uppercase();
        if let Some(c) = self.cards.iter_mut().find(|c| c.0 == key) {
            c.1 = Some(value);
            c.2 = comment.to_string();
        } else {
            self.cards.push((key, Some(value), comment.to_string()));
        }
    }

    /// Append a COMMENT or HISTORY line.
    pub fn add_text(&mut self, key: &str, text: &str) {
        self.cards.push((key.to_ascii_uppercase(), None, text.to_string()));
    }

    /// Every card in order: key, value (none for COMMENT, HISTORY and blank cards), comment.
    pub fn cards(&self) -> impl Iterator<Item = (&str, Option<&Value>, &str)> {
        self.cards.iter().map(|(k, v, c)| (k.as_str(), v.as_ref(), c.as_str()))
    }

    /// The value of a keyword.
    pub fn get(&self, key: &str) -> Option<&Value> {
        let key = key.to_ascii_uppercase();
        self.cards.iter().find(|c| c.0 == key).and_then(|c| c.1.as_ref())
    }

    /// A numeric keyword.
    pub fn get_f64(&self, key: &str) -> Option<f64> {
        self.get(key).and_then(Value::as_f64)
    }

    /// A string keyword.
    pub fn get_str(&self, key: &str) -> Option<&str> {
        self.get(key).and_then(Value::as_str)
    }

    /// A required numeric keyword.
    pub fn require_f64(&self, key: &str) -> Result<f64, FitsError> {
        match self.get(key) {
            None => Err(FitsError::MissingKeyword(key.to_string())),
            Some(v) => v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| FitsError::BadKeyword {
                key: key.to_string(),
                reason: format!("expected a number, got {v:?}"),
            }),
        }
    }

    /// A required string keyword.
    pub fn require_str(&self, key: &str) -> Result<&str, FitsError> {
        match self.get(key) {
            None => Err(FitsError::MissingKeyword(key.to_string())),
            Some(v) => v.as_str().ok_or_else(|| FitsError::BadKeyword {
                key: key.to_string(),
                reason: format!("expected a string, got {v:?}"),
            }),
        }
    }

    /// Keywords other than the structural ones, in order (for copying into another header).
    pub fn user_cards(&self) -> impl Iterator<Item = &(String, Option<Value>, String)> {
        const STRUCTURAL: [&str; 12] = [
            "SIMPLE", "BITPIX", "NAXIS", "NAXIS1", "NAXIS2", "EXTEND", "BZERO", "BSCALE", "XTENSION", "PCOUNT",
            "GCOUNT", "TFIELDS",
        ];
        self.cards.iter().filter(|c| {
            !STRUCTURAL.contains(&c.0.as_str())
                && !c.0.starts_with("TFORM")
                && !c.0.starts_with("TTYPE")
                && !c.0.starts_with("TUNIT")
        })
    }

    fn render(&self, out: &mut Vec<u8>) {
        let mut text = String::new();
        for (key, value, comment) in &self.cards {
            let mut card = String::with_capacity(80);
            match value {
                None => {
                    let _ = write!(card, "{key:<8}{comment}");
                }
                Some(v) => {
                    let v = match v {
                        Value::Logical(b) => format!("{:>20}", if *b { "T" } else { "F" }),
                        Value::Int(i) => format!("{i:>20}"),
                        Value::Float(f) => format!("{:>20}", format_float(*f)),
                        Value::Str(s) => format!("{:<20}", format!("'{:<8}'", s.replace('\'', "''"))),
                    };
                    let _ = write!(card, "{key:<8}= {v}");
                    if !comment.is_empty() {
                        let _ = write!(card, " / {comment}");
                    }
                }
            }
            let mut card: String = card.chars().filter(|c| c.is_ascii() && !c.is_ascii_control()).take(CARD).collect();
            while card.len() < CARD {
                card.push(' ');
            }
            text.push_str(&card);
        }
        let mut end = String::from("END");
        while end.len() < CARD {
            end.push(' ');
        }
        text.push_str(&end);
        out.extend_from_slice(text.as_bytes());
        pad(out, b' ');
    }
}

fn format_float(f: f64) -> String {
    if !f.is_finite() {
        return "0.0".into();
    }
    let s = format!("{f:.15E}");
    // Keep the mantissa short where exact.
    let short = format!("{f}");
    if short.len() <= 20 && short.parse::<f64>().ok() == Some(f) {
        if short.contains('.') || short.contains('e') || short.contains('E') {
            short.replace('e', "E")
        } else {
            format!("{short}.0")
        }
    } else {
        s
    }
}

fn pad(out: &mut Vec<u8>, byte: u8) {
    while out.len() % BLOCK != 0 {
        out.push(byte);
    }
}

fn parse_value(raw: &str, key: &str) -> Result<Option<Value>, FitsError> {
    let t = raw.trim_start();
    if let Some(rest) = t.strip_prefix('\'') {
        // String: up to the closing quote not followed by another quote.
        let mut s = String::new();
        let mut chars = rest.chars().peekable();
        loop {
            match chars.next() {
                None => return Err(FitsError::BadKeyword { key: key.into(), reason: "unterminated string".into() }),
                Some('\'') => {
                    if chars.peek() == Some(&'\'') {
                        chars.next();
                        s.push('\'');
                    } else {
                        break;
                    }
                }
                Some(c) => s.push(c),
            }
        }
        return Ok(Some(Value::Str(s.trim_end().to_string())));
    }
    let v = t.split('/').next().unwrap_or("").trim();
    if v.is_empty() {
        return Ok(None);
    }
    if v == "T" {
        return Ok(Some(Value::Logical(true)));
    }
    if v == "F" {
        return Ok(Some(Value::Logical(false)));
    }
    if let Ok(i) = v.parse::<i64>() {
        return Ok(Some(Value::Int(i)));
    }
    if let Ok(f) = v.replace(['D', 'd'], "E").parse::<f64>() {
        return Ok(Some(Value::Float(f)));
    }
    // Complex numbers and anything else: kept as text, never an error.
    Ok(Some(Value::Str(v.to_string())))
}

/// Parse one header starting at `offset`; returns the header and the offset of its data.
fn read_header(bytes: &[u8], offset: usize) -> Result<(Header, usize), FitsError> {
    let mut header = Header::new();
    let mut pos = offset;
    loop {
        if pos + CARD > bytes.len() {
            return Err(FitsError::Truncated(format!("header at byte {offset} has no END card")));
        }
        let card = &bytes[pos..pos + CARD];
        pos += CARD;
        if !card.iter().all(|b| (32..127).contains(b)) {
            return Err(FitsError::NotFits(format!("non-ASCII bytes in header card at byte {}", pos - CARD)));
        }
        // The check above makes this valid UTF-8.
        let text = std::str::from_utf8(card).unwrap_or_default();
        let key = text[..8].trim_end().to_string();
        if key == "END" {
            break;
        }
        if text.len() >= 10 && &text[8..10] == "= " {
            let value = parse_value(&text[10..], &key)?;
            let comment = text[10..].split_once(" /").map(|(_, c)| c.trim().to_string()).unwrap_or_default();
            header.cards.push((key, value, comment));
        } else if !key.is_empty() {
            header.cards.push((key, None, text[8..].trim_end().to_string()));
        }
    }
    let data = offset + (pos - offset).div_ceil(BLOCK) * BLOCK;
    Ok((header, data))
}

fn int_key(h: &Header, key: &str) -> Result<i64, FitsError> {
    match h.get(key) {
        None => Err(FitsError::MissingKeyword(key.into())),
        Some(Value::Int(i)) => Ok(*i),
        Some(v) => Err(FitsError::BadKeyword { key: key.into(), reason: format!("expected an integer, got {v:?}") }),
    }
}

/// A 2-D image with its header, pixels as f32 in row-major order (x along NAXIS1 fastest).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    /// Columns (NAXIS1).
    pub nx: usize,
    /// Rows (NAXIS2).
    pub ny: usize,
    /// Pixels, `data[y * nx + x]`, physical values (BZERO/BSCALE applied).
    pub data: Vec<f32>,
    /// The header (structural keywords included as read).
    pub header: Header,
}

/// A binary-table column.
#[derive(Debug, Clone, PartialEq)]
pub enum Column {
    /// 64-bit floats (TFORM D).
    F64(Vec<f64>),
    /// 32-bit integers (TFORM J).
    I32(Vec<i32>),
    /// 64-bit integers (TFORM K).
    I64(Vec<i64>),
    /// Fixed-width strings (TFORM nA).
    Str(Vec<String>, usize),
}

impl Column {
    fn len(&self) -> usize {
        match self {
            Column::F64(v) => v.len(),
            Column::I32(v) => v.len(),
            Column::I64(v) => v.len(),
            Column::Str(v, _) => v.len(),
        }
    }

    fn width(&self) -> usize {
        match self {
            Column::F64(_) | Column::I64(_) => 8,
            Column::I32(_) => 4,
            Column::Str(_, w) => *w,
        }
    }

    fn tform(&self) -> String {
        match self {
            Column::F64(_) => "1D".into(),
            Column::I32(_) => "1J".into(),
            Column::I64(_) => "1K".into(),
            Column::Str(_, w) => format!("{w}A"),
        }
    }
}

/// A binary table: named columns of equal length.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {
    /// Extension name (EXTNAME).
    pub name: String,
    /// Columns in order.
    pub columns: Vec<(String, Column)>,
    /// Extra header keywords.
    pub header: Header,
}

impl Table {
    /// Number of rows (0 for no columns).
    pub fn n_rows(&self) -> usize {
        self.columns.first().map(|c| c.1.len()).unwrap_or(0)
    }

    /// A column by name.
    pub fn column(&self, name: &str) -> Option<&Column> {
        self.columns.iter().find(|c| c.0 == name).map(|c| &c.1)
    }
}

/// Read the primary image of a FITS file held in memory.
pub fn read_image(bytes: &[u8]) -> Result<Image, FitsError> {
    if bytes.len() < BLOCK {
        return Err(FitsError::Truncated(format!("{} bytes, less than one 2880-byte block", bytes.len())));
    }
    if &bytes[..9] != b"SIMPLE  =" {
        return Err(FitsError::NotFits("the first card is not SIMPLE".into()));
    }
    let (header, data_start) = read_header(bytes, 0)?;
    if header.get("SIMPLE") != Some(&Value::Logical(true)) {
        return Err(FitsError::BadKeyword { key: "SIMPLE".into(), reason: "must be T".into() });
    }
    let bitpix = int_key(&header, "BITPIX")?;
    let naxis = int_key(&header, "NAXIS")?;
    if naxis != 2 {
        return Err(FitsError::Unsupported(format!("NAXIS = {naxis}; an AG frame has 2 axes")));
    }
    let nx = int_key(&header, "NAXIS1")?;
    let ny = int_key(&header, "NAXIS2")?;
    if nx <= 0 || ny <= 0 {
        return Err(FitsError::BadKeyword { key: "NAXIS1/NAXIS2".into(), reason: format!("image is {nx} x {ny}") });
    }
    let (nx, ny) = (nx as usize, ny as usize);
    let n = nx
        .checked_mul(ny)
        .filter(|n| *n <= MAX_PIXELS)
        .ok_or_else(|| FitsError::Unsupported(format!("image of {nx} x {ny} pixels is too large")))?;
    let bzero = header.get_f64("BZERO").unwrap_or(0.0);
    let bscale = header.get_f64("BSCALE").unwrap_or(1.0);
    if !bzero.is_finite() || !bscale.is_finite() {
        return Err(FitsError::BadKeyword { key: "BZERO/BSCALE".into(), reason: "not finite".into() });
    }
    let width = match bitpix {
        8 => 1,
        16 => 2,
        32 => 4,
        -32 => 4,
        -64 => 8,
        other => {
            return Err(FitsError::BadKeyword {
                key: "BITPIX".into(),
                reason: format!("{other} is not one of 8, 16, 32, -32, -64"),
            })
        }
    };
    let need = n * width;
    let raw = bytes.get(data_start..data_start + need).ok_or_else(|| {
        FitsError::Truncated(format!(
            "data of {nx} x {ny} pixels at BITPIX {bitpix} need {need} bytes, file has {}",
            bytes.len().saturating_sub(data_start)
        ))
    })?;
    let mut data = Vec::with_capacity(n);
    let scale = |v: f64| (v * bscale + bzero) as f32;
    match bitpix {
        8 => {
            let table: Vec<f32> = (0..=255u8).map(|b| scale(b as f64)).collect();
            data.extend(raw.iter().map(|&b| table[b as usize]))
        }
        16 => {
            // Camera frames are 16-bit: one table of the 65536 scaled values (the same
            // arithmetic, so the same bits) costs less than scaling a megapixel one by one.
            let table: Vec<f32> = (0..=u16::MAX).map(|u| scale(u as i16 as f64)).collect();
            data.extend(raw.chunks_exact(2).map(|c| table[u16::from_be_bytes([c[0], c[1]]) as usize]))
        }
        32 => data.extend(raw.chunks_exact(4).map(|c| scale(i32::from_be_bytes([c[0], c[1], c[2], c[3]]) as f64))),
        -32 => data.extend(raw.chunks_exact(4).map(|c| scale(f32::from_be_bytes([c[0], c[1], c[2], c[3]]) as f64))),
        _ => data.extend(
            raw.chunks_exact(8).map(|c| scale(f64::from_be_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))),
        ),
    }
    Ok(Image { nx, ny, data, header })
}

/// How to store image pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Storage {
    /// BITPIX -32 (f32).
    Float32,
    /// BITPIX 16 with BZERO 32768: unsigned 16-bit camera counts (clipped to 0..65535, rounded).
    Unsigned16,
}

/// Serialise an image as a primary HDU, followed by binary-table extensions.
pub fn write_fits(image: &Image, storage: Storage, tables: &[Table]) -> Vec<u8> {
    let mut h = Header::new();
    h.set("SIMPLE", Value::Logical(true), "conforms to FITS standard");
    h.set("BITPIX", Value::Int(if storage == Storage::Float32 { -32 } else { 16 }), "");
    if image.nx == 0 || image.ny == 0 {
        // No image: an empty primary HDU (tables follow).
        h.set("NAXIS", Value::Int(0), "");
    } else {
        h.set("NAXIS", Value::Int(2), "");
        h.set("NAXIS1", Value::Int(image.nx as i64), "");
        h.set("NAXIS2", Value::Int(image.ny as i64), "");
    }
    h.set("EXTEND", Value::Logical(true), "");
    if storage == Storage::Unsigned16 {
        h.set("BZERO", Value::Int(32768), "unsigned 16-bit data");
        h.set("BSCALE", Value::Int(1), "");
    }
    for (k, v, c) in image.header.user_cards() {
        match v {
            Some(v) => h.set(k, v.clone(), c),
            None => h.add_text(k, c),
        }
    }
    let mut out = Vec::with_capacity(BLOCK + image.data.len() * 4);
    h.render(&mut out);
    match storage {
        Storage::Float32 => {
            for v in &image.data {
                out.extend_from_slice(&v.to_be_bytes());
            }
        }
        Storage::Unsigned16 => {
            for v in &image.data {
                let u = if v.is_finite() { v.round().clamp(0.0, 65535.0) as i32 } else { 0 };
                out.extend_from_slice(&((u - 32768) as i16).to_be_bytes());
            }
        }
    }
    pad(&mut out, 0);
    for t in tables {
        write_table(t, &mut out);
    }
    out
}

fn write_table(t: &Table, out: &mut Vec<u8>) {
    let rows = t.n_rows();
    let row_bytes: usize = t.columns.iter().map(|c| c.1.width()).sum();
    let mut h = Header::new();
    h.set("XTENSION", Value::Str("BINTABLE".into()), "binary table");
    h.set("BITPIX", Value::Int(8), "");
    h.set("NAXIS", Value::Int(2), "");
    h.set("NAXIS1", Value::Int(row_bytes as i64), "bytes per row");
    h.set("NAXIS2", Value::Int(rows as i64), "rows");
    h.set("PCOUNT", Value::Int(0), "");
    h.set("GCOUNT", Value::Int(1), "");
    h.set("TFIELDS", Value::Int(t.columns.len() as i64), "");
    for (i, (name, col)) in t.columns.iter().enumerate() {
        h.set(&format!("TTYPE{}", i + 1), Value::Str(name.clone()), "");
        h.set(&format!("TFORM{}", i + 1), Value::Str(col.tform()), "");
    }
    if !t.name.is_empty() {
        h.set("EXTNAME", Value::Str(t.name.clone()), "");
    }
    for (k, v, c) in t.header.user_cards() {
        if let Some(v) = v {
            h.set(k, v.clone(), c);
        }
    }
    h.render(out);
    for r in 0..rows {
        for (_, col) in &t.columns {
            match col {
                Column::F64(v) => out.extend_from_slice(&v[r].to_be_bytes()),
                Column::I32(v) => out.extend_from_slice(&v[r].to_be_bytes()),
                Column::I64(v) => out.extend_from_slice(&v[r].to_be_bytes()),
                Column::Str(v, w) => {
                    let mut b: Vec<u8> = v[r].bytes().filter(|b| b.is_ascii()).take(*w).collect();
                    b.resize(*w, b' ');
                    out.extend_from_slice(&b);
                }
            }
        }
    }
    pad(out, 0);
}

/// Read every binary-table extension after the primary HDU.
pub fn read_tables(bytes: &[u8]) -> Result<Vec<Table>, FitsError> {
    // The primary HDU may be an image or empty (NAXIS = 0, as a telemetry file's is).
    let (h0, data) = read_header(bytes, 0)?;
    let bitpix = int_key(&h0, "BITPIX")?;
    let naxis = int_key(&h0, "NAXIS")?;
    if !(0..=3).contains(&naxis) {
        return Err(FitsError::Unsupported(format!("primary NAXIS = {naxis}")));
    }
    let mut size = if naxis == 0 { 0usize } else { bitpix.unsigned_abs() as usize / 8 };
    for i in 1..=naxis {
        let n = int_key(&h0, &format!("NAXIS{i}"))?;
        if n < 0 || n as usize > MAX_PIXELS {
            return Err(FitsError::BadKeyword { key: format!("NAXIS{i}"), reason: format!("{n}") });
        }
        size = size.saturating_mul(n as usize);
    }
    let mut pos = data + size.div_ceil(BLOCK) * BLOCK;
    let mut tables = Vec::new();
    while pos + BLOCK <= bytes.len() {
        let (h, data) = read_header(bytes, pos)?;
        if h.get_str("XTENSION") != Some("BINTABLE") {
            return Err(FitsError::Unsupported(format!(
                "extension at byte {pos} is {:?}, not BINTABLE",
                h.get_str("XTENSION")
            )));
        }
        let row_bytes = int_key(&h, "NAXIS1")?;
        let rows = int_key(&h, "NAXIS2")?;
        let fields = int_key(&h, "TFIELDS")?;
        if row_bytes < 0 || rows < 0 || !(0..=999).contains(&fields) {
            return Err(FitsError::BadKeyword {
                key: "NAXIS1/NAXIS2/TFIELDS".into(),
                reason: "negative or out of range".into(),
            });
        }
        let (row_bytes, rows) = (row_bytes as usize, rows as usize);
        let size = row_bytes
            .checked_mul(rows)
            .filter(|s| *s <= MAX_PIXELS * 8)
            .ok_or_else(|| FitsError::Unsupported("table too large".into()))?;
        let raw = bytes
            .get(data..data + size)
            .ok_or_else(|| FitsError::Truncated(format!("table at byte {pos} needs {size} bytes of data")))?;
        let mut columns = Vec::new();
        let mut offset = 0usize;
        for i in 1..=fields {
            let name = h.get_str(&format!("TTYPE{i}")).unwrap_or("").to_string();
            let tform = h.require_str(&format!("TFORM{i}"))?.trim().to_string();
            let (count, code) = tform.split_at(tform.find(|c: char| c.is_ascii_alphabetic()).ok_or_else(|| {
                FitsError::BadKeyword { key: format!("TFORM{i}"), reason: format!("{tform:?} has no type code") }
            })?);
            let count: usize = if count.is_empty() {
                1
            } else {
                count.parse().map_err(|_| FitsError::BadKeyword {
                    key: format!("TFORM{i}"),
                    reason: format!("bad repeat count in {tform:?}"),
                })?
            };
            let code = code.chars().next().unwrap_or(' ');
            let width = match code {
                'D' | 'K' => 8 * count,
                'J' => 4 * count,
                'A' => count,
                other => {
                    return Err(FitsError::Unsupported(format!(
                        "column {name:?} has TFORM {other}; supported: D, J, K, A"
                    )))
                }
            };
            if (code != 'A' && count != 1) || offset + width > row_bytes {
                return Err(FitsError::Unsupported(format!(
                    "column {name:?} ({tform}) does not fit the row or is a vector"
                )));
            }
            let cell = |r: usize| &raw[r * row_bytes + offset..r * row_bytes + offset + width];
            let col = match code {
                'D' => {
                    Column::F64((0..rows).map(|r| f64::from_be_bytes(cell(r).try_into().unwrap_or([0; 8]))).collect())
                }
                'K' => {
                    Column::I64((0..rows).map(|r| i64::from_be_bytes(cell(r).try_into().unwrap_or([0; 8]))).collect())
                }
                'J' => {
                    Column::I32((0..rows).map(|r| i32::from_be_bytes(cell(r).try_into().unwrap_or([0; 4]))).collect())
                }
                _ => Column::Str(
                    (0..rows).map(|r| String::from_utf8_lossy(cell(r)).trim_end().to_string()).collect(),
                    count,
                ),
            };
            columns.push((name, col));
            offset += width;
        }
        tables.push(Table { name: h.get_str("EXTNAME").unwrap_or("").to_string(), columns, header: h });
        pos = data + size.div_ceil(BLOCK) * BLOCK;
    }
    Ok(tables)
}
