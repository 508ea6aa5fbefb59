//! The INDI protocol (version 1.7): what a server sends, read from a stream of top-level XML
//! elements, and what a client sends, written as text.
//!
//! A server sends `def*Vector` (a property and its elements, once), `set*Vector` (new values
//! and state), `delProperty` and `message`. Every value travels as element text: numbers as
//! decimals or sexagesimal (`12:30:15.5`), switches `On`/`Off`, lights as states, BLOBs as
//! base64 with their format (`.fits`). The reader bounds one message's size, so a server that
//! never ends an element cannot make the client hold more than that.

use std::io::BufRead;

use base64::Engine as _;
use quick_xml::events::{BytesStart, Event};

use crate::IndiError;

/// A property's kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Numbers.
    Number,
    /// Texts.
    Text,
    /// Switches.
    Switch,
    /// Lights (read-only states).
    Light,
    /// Binary large objects (images).
    Blob,
}

impl Kind {
    fn of(word: &str) -> Option<Kind> {
        Some(match word {
            "Number" => Kind::Number,
            "Text" => Kind::Text,
            "Switch" => Kind::Switch,
            "Light" => Kind::Light,
            "BLOB" => Kind::Blob,
            _ => return None,
        })
    }

    /// The word in the element names (`defNumberVector`, `oneNumber`).
    pub fn word(self) -> &'static str {
        match self {
            Kind::Number => "Number",
            Kind::Text => "Text",
            Kind::Switch => "Switch",
            Kind::Light => "Light",
            Kind::Blob => "BLOB",
        }
    }
}

/// A property's state.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PropState {
    /// Nothing going on.
    Idle,
    /// Done, fine.
    Ok,
    /// Under way.
    Busy,
    /// Failed.
    Alert,
}

impl PropState {
    fn of(word: &str) -> Option<PropState> {
        Some(match word {
            "Idle" => PropState::Idle,
            "Ok" => PropState::Ok,
            "Busy" => PropState::Busy,
            "Alert" => PropState::Alert,
            _ => return None,
        })
    }
}

/// One element's value.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// A number.
    Number(f64),
    /// A text.
    Text(String),
    /// A switch.
    Switch(bool),
    /// A light.
    Light(PropState),
    /// A BLOB: its format (`.fits`) and bytes.
    Blob {
        /// As the server named it.
        format: String,
        /// Decoded.
        data: Vec<u8>,
    },
}

/// One element of a vector.
#[derive(Debug, Clone, PartialEq)]
pub struct Element {
    /// Its name.
    pub name: String,
    /// Its value.
    pub value: Value,
    /// Numbers' limits when defined (min, max).
    pub range: Option<(f64, f64)>,
}

/// A property vector as defined or updated.
#[derive(Debug, Clone, PartialEq)]
pub struct Vector {
    /// Device.
    pub device: String,
    /// Property.
    pub name: String,
    /// Kind.
    pub kind: Kind,
    /// State (an update may leave it out).
    pub state: Option<PropState>,
    /// The server's message with it, if any.
    pub message: Option<String>,
    /// The server's timeout for a change (s), if given.
    pub timeout: Option<f64>,
    /// Elements (an update may carry only some).
    pub elements: Vec<Element>,
}

impl Vector {
    /// An element's value.
    pub fn get(&self, name: &str) -> Option<&Value> {
        self.elements.iter().find(|e| e.name == name).map(|e| &e.value)
    }

    /// A number element.
    pub fn number(&self, name: &str) -> Option<f64> {
        match self.get(name) {
            Some(Value::Number(v)) => Some(*v),
            _ => None,
        }
    }

    /// A switch element.
    pub fn switch(&self, name: &str) -> Option<bool> {
        match self.get(name) {
            Some(Value::Switch(v)) => Some(*v),
            _ => None,
        }
    }

    /// Apply an update: state, message and the elements it carries.
    pub fn update(&mut self, from: Vector) {
        if from.state.is_some() {
            self.state = from.state;
        }
        self.message = from.message;
        if from.timeout.is_some() {
            self.timeout = from.timeout;
        }
        for e in from.elements {
            match self.elements.iter_mut().find(|x| x.name == e.name) {
                Some(x) => x.value = e.value,
                None => self.elements.push(e),
            }
        }
    }
}

/// What a server sends.
#[derive(Debug, Clone, PartialEq)]
pub enum Message {
    /// A property defined.
    Def(Vector),
    /// A property's new values.
    Set(Vector),
    /// A property (or, with no name, every property of the device) gone.
    Del {
        /// Device.
        device: String,
        /// Property, or all.
        name: Option<String>,
    },
    /// A text message from a device or the server.
    Text {
        /// Device, if any.
        device: Option<String>,
        /// What it says.
        text: String,
    },
    /// Something else a client need not act on (`getProperties` from a chained server, a
    /// `new*Vector` echoed): its element name.
    Other(String),
}

/// A number as INDI writes it: a decimal, or sexagesimal (`-12:30:15.5`, `12 30 15`, `12:30`).
pub fn parse_number(text: &str) -> Option<f64> {
    let t = text.trim();
    if let Ok(v) = t.parse::<f64>() {
        return v.is_finite().then_some(v);
    }
    let negative = t.starts_with('-');
    let parts: Vec<&str> = t.trim_start_matches(['-', '+']).split([':', ' ', ';']).filter(|p| !p.is_empty()).collect();
    if parts.is_empty() || parts.len() > 3 {
        return None;
    }
    let mut v = 0.0;
    for (k, p) in parts.iter().enumerate() {
        let x: f64 = p.parse().ok().filter(|x: &f64| x.is_finite() && *x >= 0.0)?;
        v += x / 60f64.powi(k as i32);
    }
    Some(if negative { -v } else { v })
}

/// A reader of server messages over any byte stream, each bounded to `max_bytes`.
pub struct Reader<R: BufRead> {
    xml: quick_xml::Reader<Bounded<R>>,
    buf: Vec<u8>,
}

/// Counts the bytes of the message being read and refuses past the bound.
struct Bounded<R> {
    inner: R,
    used: usize,
    max: usize,
}

impl<R: std::io::Read> std::io::Read for Bounded<R> {
    fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        let n = self.inner.read(buf)?;
        self.used += n;
        Ok(n)
    }
}

impl<R: BufRead> BufRead for Bounded<R> {
    fn fill_buf(&mut self) -> std::io::Result<&[u8]> {
        if self.used > self.max {
            return Err(std::io::Error::other(format!("a message over {} bytes", self.max)));
        }
        self.inner.fill_buf()
    }

    fn consume(&mut self, amt: usize) {
        self.used += amt;
        self.inner.consume(amt)
    }
}

fn attributes(e: &BytesStart) -> Result<Vec<(String, String)>, IndiError> {
    let mut out = Vec::new();
    for a in e.attributes() {
        let a = a.map_err(|err| IndiError::Xml(format!("bad attribute in <{}>: {err}", tag(e))))?;
        let value =
            a.unescape_value().map_err(|err| IndiError::Xml(format!("bad attribute value in <{}>: {err}", tag(e))))?;
        out.push((String::from_utf8_lossy(a.key.as_ref()).into_owned(), value.into_owned()));
    }
    Ok(out)
}

fn tag(e: &BytesStart) -> String {
    String::from_utf8_lossy(e.name().as_ref()).into_owned()
}

fn attr<'a>(attrs: &'a [(String, String)], key: &str) -> Option<&'a str> {
    attrs.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
}

impl<R: BufRead> Reader<R> {
    /// Read from `inner`, refusing a single message over `max_bytes`.
    pub fn new(inner: R, max_bytes: usize) -> Reader<R> {
        let mut xml = quick_xml::Reader::from_reader(Bounded { inner, used: 0, max: max_bytes });
        xml.config_mut().trim_text(true);
        Reader { xml, buf: Vec::new() }
    }

    /// The next message; `None` when the stream ends between messages.
    pub fn next_message(&mut self) -> Result<Option<Message>, IndiError> {
        self.xml.get_mut().used = 0;
        loop {
            self.buf.clear();
            let event = self.xml.read_event_into(&mut self.buf).map_err(xml_error)?;
            let (start, empty) = match event {
                Event::Start(e) => (e.into_owned(), false),
                Event::Empty(e) => (e.into_owned(), true),
                Event::Eof => return Ok(None),
                Event::End(e) => {
                    return Err(IndiError::Xml(format!(
                        "</{}> closes nothing",
                        String::from_utf8_lossy(e.name().as_ref())
                    )))
                }
                Event::Text(t) => {
                    let s = String::from_utf8_lossy(&t).trim().to_string();
                    if s.is_empty() {
                        continue;
                    }
                    return Err(IndiError::Xml(format!("text outside any element: {:?}", clip(&s))));
                }
                // Declarations, comments, processing instructions: nothing to act on.
                _ => continue,
            };
            return self.message(&start, empty).map(Some);
        }
    }

    fn message(&mut self, start: &BytesStart, empty: bool) -> Result<Message, IndiError> {
        let name = tag(start);
        let attrs = attributes(start)?;
        let vector_kind =
            |prefix: &str| name.strip_prefix(prefix).and_then(|r| r.strip_suffix("Vector")).and_then(Kind::of);
        if let Some(kind) = vector_kind("def") {
            return Ok(Message::Def(self.vector(&name, kind, &attrs, empty, "def")?));
        }
        if let Some(kind) = vector_kind("set") {
            return Ok(Message::Set(self.vector(&name, kind, &attrs, empty, "one")?));
        }
        let msg = match name.as_str() {
            "delProperty" => Message::Del {
                device: attr(&attrs, "device")
                    .ok_or_else(|| IndiError::Protocol("<delProperty> without a device".into()))?
                    .to_string(),
                name: attr(&attrs, "name").map(str::to_string),
            },
            "message" => Message::Text {
                device: attr(&attrs, "device").map(str::to_string),
                text: attr(&attrs, "message").unwrap_or("").to_string(),
            },
            other => Message::Other(other.to_string()),
        };
        if !empty {
            self.skip_to_end(&name)?;
        }
        Ok(msg)
    }

    fn skip_to_end(&mut self, name: &str) -> Result<(), IndiError> {
        let mut depth = 1usize;
        loop {
            self.buf.clear();
            match self.xml.read_event_into(&mut self.buf).map_err(xml_error)? {
                Event::Start(_) => depth += 1,
                Event::End(_) => {
                    depth -= 1;
                    if depth == 0 {
                        return Ok(());
                    }
                }
                Event::Eof => return Err(IndiError::Xml(format!("the stream ended inside <{name}>"))),
                _ => {}
            }
        }
    }

    fn vector(
        &mut self,
        tag_name: &str,
        kind: Kind,
        attrs: &[(String, String)],
        empty: bool,
        child_prefix: &str,
    ) -> Result<Vector, IndiError> {
        let need = |key: &str| {
            attr(attrs, key)
                .map(str::to_string)
                .ok_or_else(|| IndiError::Protocol(format!("<{tag_name}> without a {key}")))
        };
        let (device, name) = (need("device")?, need("name")?);
        let state = match attr(attrs, "state") {
            None => None,
            Some(s) => Some(PropState::of(s).ok_or_else(|| {
                IndiError::Protocol(format!("{device}.{name}: state {s:?} is not Idle, Ok, Busy or Alert"))
            })?),
        };
        let timeout = attr(attrs, "timeout").and_then(parse_number);
        let message = attr(attrs, "message").map(str::to_string);
        let mut v = Vector { device, name, kind, state, message, timeout, elements: Vec::new() };
        if empty {
            return Ok(v);
        }
        let child = format!("{child_prefix}{}", kind.word());
        loop {
            self.buf.clear();
            let (e, child_empty) = match self.xml.read_event_into(&mut self.buf).map_err(xml_error)? {
                Event::Start(e) => (e.into_owned(), false),
                Event::Empty(e) => (e.into_owned(), true),
                Event::End(_) => return Ok(v),
                Event::Eof => {
                    return Err(IndiError::Xml(format!("the stream ended inside <{tag_name}> {}.{}", v.device, v.name)))
                }
                _ => continue,
            };
            let ename = tag(&e);
            if ename != child {
                return Err(IndiError::Protocol(format!("{}.{}: <{ename}> inside <{tag_name}>", v.device, v.name)));
            }
            let eattrs = attributes(&e)?;
            let el_name = attr(&eattrs, "name")
                .ok_or_else(|| IndiError::Protocol(format!("{}.{}: an element without a name", v.device, v.name)))?
                .to_string();
            let text = if child_empty { String::new() } else { self.element_text(&ename)? };
            let what = || format!("{}.{}.{el_name}", v.device, v.name);
            let value = match kind {
                Kind::Number => Value::Number(
                    parse_number(&text)
                        .ok_or_else(|| IndiError::Protocol(format!("{}: {:?} is not a number", what(), clip(&text))))?,
                ),
                Kind::Text => Value::Text(text),
                Kind::Switch => Value::Switch(match text.trim() {
                    "On" => true,
                    "Off" => false,
                    other => {
                        return Err(IndiError::Protocol(format!(
                            "{}: switch {:?} is not On or Off",
                            what(),
                            clip(other)
                        )))
                    }
                }),
                Kind::Light => Value::Light(PropState::of(text.trim()).ok_or_else(|| {
                    IndiError::Protocol(format!("{}: light {:?} is not a state", what(), clip(&text)))
                })?),
                Kind::Blob => {
                    let format = attr(&eattrs, "format").unwrap_or("").to_string();
                    let compact: Vec<u8> = text.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
                    let data = base64::engine::general_purpose::STANDARD
                        .decode(&compact)
                        .map_err(|e| IndiError::Protocol(format!("{}: the BLOB is not base64: {e}", what())))?;
                    if let Some(size) = attr(&eattrs, "size").and_then(|s| s.trim().parse::<usize>().ok()) {
                        // A compressed BLOB (`.fits.z`) gives the uncompressed size; only a plain
                        // one can be checked.
                        if !format.ends_with(".z") && size != data.len() {
                            return Err(IndiError::Protocol(format!(
                                "{}: the BLOB has {} bytes, its size says {size}",
                                what(),
                                data.len()
                            )));
                        }
                    }
                    Value::Blob { format, data }
                }
            };
            let range = match (attr(&eattrs, "min").and_then(parse_number), attr(&eattrs, "max").and_then(parse_number))
            {
                (Some(a), Some(b)) => Some((a, b)),
                _ => None,
            };
            v.elements.push(Element { name: el_name, value, range });
        }
    }

    fn element_text(&mut self, ename: &str) -> Result<String, IndiError> {
        let mut text = String::new();
        loop {
            self.buf.clear();
            match self.xml.read_event_into(&mut self.buf).map_err(xml_error)? {
                Event::Text(t) => {
                    let s = t.unescape().map_err(|e| IndiError::Xml(format!("<{ename}>: {e}")))?;
                    text.push_str(&s);
                }
                Event::CData(c) => text.push_str(&String::from_utf8_lossy(&c)),
                Event::End(_) => return Ok(text.trim().to_string()),
                Event::Start(e) => {
                    return Err(IndiError::Protocol(format!(
                        "<{}> inside <{ename}>",
                        String::from_utf8_lossy(e.name().as_ref())
                    )))
                }
                Event::Eof => return Err(IndiError::Xml(format!("the stream ended inside <{ename}>"))),
                _ => {}
            }
        }
    }
}

fn xml_error(e: quick_xml::Error) -> IndiError {
    match e {
        quick_xml::Error::Io(io) => IndiError::Io(io.to_string()),
        other => IndiError::Xml(other.to_string()),
    }
}

fn clip(s: &str) -> String {
    s.chars().take(40).collect()
}

fn escape(s: &str) -> String {
    quick_xml::escape::escape(s).into_owned()
}

/// `getProperties`, for every device or one.
pub fn get_properties(device: Option<&str>) -> String {
    match device {
        Some(d) => format!("<getProperties version=\"1.7\" device=\"{}\"/>\n", escape(d)),
        None => "<getProperties version=\"1.7\"/>\n".to_string(),
    }
}

/// `enableBLOB` for a device: `Never`, `Also` or `Only`.
pub fn enable_blob(device: &str, mode: &str) -> String {
    format!("<enableBLOB device=\"{}\">{}</enableBLOB>\n", escape(device), escape(mode))
}

/// A `new*Vector` setting elements (numbers written with full precision).
pub fn new_vector(kind: Kind, device: &str, name: &str, elements: &[(&str, Value)]) -> String {
    let word = kind.word();
    let mut out = format!("<new{word}Vector device=\"{}\" name=\"{}\">\n", escape(device), escape(name));
    for (el, v) in elements {
        let text = match v {
            Value::Number(x) => format!("{x:.10}"),
            Value::Text(t) => escape(t),
            Value::Switch(on) => if *on { "On" } else { "Off" }.to_string(),
            Value::Light(_) | Value::Blob { .. } => continue,
        };
        out.push_str(&format!("  <one{word} name=\"{}\">{text}</one{word}>\n", escape(el)));
    }
    out.push_str(&format!("</new{word}Vector>\n"));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn read_all(text: &str) -> Result<Vec<Message>, IndiError> {
        let mut r = Reader::new(text.as_bytes(), 1 << 20);
        let mut out = Vec::new();
        while let Some(m) = r.next_message()? {
            out.push(m);
        }
        Ok(out)
    }

    #[test]
    fn numbers_decimal_and_sexagesimal() {
        assert_eq!(parse_number(" 12.5 "), Some(12.5));
        assert_eq!(parse_number("12:30:36"), Some(12.51));
        assert_eq!(parse_number("-0:30"), Some(-0.5));
        assert_eq!(parse_number("+5 15"), Some(5.25));
        assert_eq!(parse_number("nan"), None);
        assert_eq!(parse_number("1:2:3:4"), None);
        assert_eq!(parse_number("1:-2"), None);
        assert_eq!(parse_number(""), None);
    }

    #[test]
    fn definitions_updates_and_blobs_are_read() {
        let blob = base64::engine::general_purpose::STANDARD.encode(b"SIMPLE  =                    T");
        let text = format!(
            "<defNumberVector device=\"CCD\" name=\"CCD_EXPOSURE\" state=\"Idle\" perm=\"rw\" timeout=\"60\">\n\
             <defNumber name=\"CCD_EXPOSURE_VALUE\" format=\"%5.2f\" min=\"0\" max=\"3600\" step=\"1\">\n1\n</defNumber>\n\
             </defNumberVector>\n\
             <setNumberVector device=\"Scope\" name=\"EQUATORIAL_EOD_COORD\" state=\"Busy\">\
             <oneNumber name=\"RA\">5:30:00</oneNumber><oneNumber name=\"DEC\">-5:15:00</oneNumber></setNumberVector>\
             <setBLOBVector device=\"CCD\" name=\"CCD1\" state=\"Ok\"><oneBLOB name=\"CCD1\" size=\"30\" format=\".fits\">\n{}\n{}\n</oneBLOB></setBLOBVector>\
             <message device=\"CCD\" timestamp=\"x\" message=\"hello &amp; bye\"/>\
             <delProperty device=\"CCD\" name=\"CCD1\"/>\
             <setSwitchVector device=\"CCD\" name=\"CONNECTION\" state=\"Alert\" message=\"no\"/>",
            &blob[..10],
            &blob[10..]
        );
        let m = read_all(&text).unwrap();
        assert_eq!(m.len(), 6);
        let Message::Def(d) = &m[0] else { panic!("{:?}", m[0]) };
        assert_eq!((d.kind, d.state, d.timeout), (Kind::Number, Some(PropState::Idle), Some(60.0)));
        assert_eq!(d.number("CCD_EXPOSURE_VALUE"), Some(1.0));
        assert_eq!(d.elements[0].range, Some((0.0, 3600.0)));
        let Message::Set(s) = &m[1] else { panic!() };
        assert_eq!((s.number("RA"), s.number("DEC")), (Some(5.5), Some(-5.25)));
        let Message::Set(b) = &m[2] else { panic!() };
        assert_eq!(
            b.get("CCD1"),
            Some(&Value::Blob { format: ".fits".into(), data: b"SIMPLE  =                    T".to_vec() })
        );
        assert_eq!(m[3], Message::Text { device: Some("CCD".into()), text: "hello & bye".into() });
        assert_eq!(m[4], Message::Del { device: "CCD".into(), name: Some("CCD1".into()) });
        let Message::Set(a) = &m[5] else { panic!() };
        assert_eq!((a.state, a.message.as_deref(), a.elements.len()), (Some(PropState::Alert), Some("no"), 0));
    }

    #[test]
    fn bad_input_is_named() {
        let cases = [
            ("<setNumberVector device=\"D\" name=\"P\"><oneNumber name=\"X\">abc</oneNumber></setNumberVector>", "D.P.X: \"abc\" is not a number"),
            ("<setSwitchVector device=\"D\" name=\"P\"><oneSwitch name=\"S\">Maybe</oneSwitch></setSwitchVector>", "switch \"Maybe\""),
            ("<setNumberVector device=\"D\" name=\"P\" state=\"Weird\"/>", "state \"Weird\""),
            ("<setNumberVector name=\"P\"/>", "without a device"),
            ("<setBLOBVector device=\"D\" name=\"B\"><oneBLOB name=\"B\" size=\"3\" format=\".fits\">!!!!</oneBLOB></setBLOBVector>", "not base64"),
            ("<setBLOBVector device=\"D\" name=\"B\"><oneBLOB name=\"B\" size=\"9\" format=\".fits\">QUJD</oneBLOB></setBLOBVector>", "has 3 bytes, its size says 9"),
            ("<setNumberVector device=\"D\" name=\"P\"><oneText name=\"X\">1</oneText></setNumberVector>", "<oneText> inside"),
            ("<setNumberVector device=\"D\" name=\"P\"><oneNumber name=\"X\">1", "ended inside"),
            ("</setNumberVector>", "</setNumberVector>` does not match"),
            ("stray words", "text outside"),
            ("<setNumberVector device=\"D\" name=\"P\"><oneNumber name=\"X\">1</oneSwitch></setNumberVector>", "oneSwitch"),
        ];
        for (text, expect) in cases {
            let err = read_all(text).expect_err(text).to_string();
            assert!(err.contains(expect), "{text}: {err}");
        }
    }

    #[test]
    fn a_message_over_the_bound_is_refused_without_holding_it() {
        let big = format!("<setTextVector device=\"D\" name=\"T\"><oneText name=\"X\">{}", "a".repeat(5_000_000));
        let mut r = Reader::new(std::io::BufReader::with_capacity(8192, big.as_bytes()), 100_000);
        let err = r.next_message().unwrap_err().to_string();
        assert!(err.contains("over 100000 bytes"), "{err}");
    }

    #[test]
    fn what_a_client_sends_is_escaped_xml() {
        let s = new_vector(Kind::Number, "A&B", "P", &[("X", Value::Number(1.5)), ("Y", Value::Number(-2.0))]);
        assert!(s.contains("device=\"A&amp;B\""), "{s}");
        let back = read_all(&s.replace("newNumberVector", "setNumberVector")).unwrap();
        let Message::Set(v) = &back[0] else { panic!() };
        assert_eq!((v.number("X"), v.number("Y")), (Some(1.5), Some(-2.0)));
        assert!(new_vector(Kind::Switch, "D", "S", &[("ON", Value::Switch(true))]).contains(">On</oneSwitch>"));
        assert_eq!(enable_blob("CCD Simulator", "Also"), "<enableBLOB device=\"CCD Simulator\">Also</enableBLOB>\n");
    }
}
