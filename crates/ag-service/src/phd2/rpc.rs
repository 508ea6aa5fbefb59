//! JSON-RPC 2.0 as PHD2's event server speaks it: one JSON value per line (a request, or an
//! array of them: a batch), answers on the same socket as the events, each a line ending in
//! CRLF. A request without an `id` is a notification (no answer). Errors: -32700 (not JSON),
//! -32600 (no method, or params neither an array nor an object), -32601 (no such method),
//! -32602 (bad parameters), 1 (the operation failed), -32603 ("too big": a line longer than
//! PHD2's 1024-byte read buffer). `params` are taken by position or by name, as PHD2 does.

use serde_json::{json, Value};

/// Longest line (bytes, newline excluded): PHD2's client read buffer is 1024 bytes.
pub const MAX_LINE: usize = 1023;

/// PHD2's error codes.
pub mod code {
    /// Not JSON.
    pub const PARSE_ERROR: i64 = -32700;
    /// Not a request.
    pub const INVALID_REQUEST: i64 = -32600;
    /// No such method.
    pub const METHOD_NOT_FOUND: i64 = -32601;
    /// Bad parameters.
    pub const INVALID_PARAMS: i64 = -32602;
    /// A line over the limit ("too big").
    pub const INTERNAL_ERROR: i64 = -32603;
    /// The operation failed.
    pub const FAILED: i64 = 1;
}

/// A method's error: code and message.
pub type RpcError = (i64, String);

/// One request.
#[derive(Debug, Clone, PartialEq)]
pub struct Request {
    /// The method.
    pub method: String,
    /// Its parameters (null when none were given).
    pub params: Value,
    /// Its id (none: a notification, not answered).
    pub id: Option<Value>,
}

impl Request {
    /// Parameter `k` of a method whose parameters are named `names` (by position in an array,
    /// or by name in an object), as PHD2 reads them.
    pub fn param(&self, names: &[&str], k: usize) -> Option<&Value> {
        match &self.params {
            Value::Array(a) => a.get(k),
            Value::Object(o) => o.get(names[k]),
            _ => None,
        }
    }
}

/// What a line holds.
#[derive(Debug, Clone, PartialEq)]
pub enum Line {
    /// One request, or its error answer.
    Single(Result<Request, Value>),
    /// A batch: each request, or its error answer.
    Batch(Vec<Result<Request, Value>>),
}

/// An error answer.
pub fn error(code: i64, message: &str, id: Option<&Value>) -> Value {
    json!({"jsonrpc": "2.0", "error": {"code": code, "message": message}, "id": id.cloned().unwrap_or(Value::Null)})
}

/// A method's answer.
pub fn answer(id: &Value, result: Result<Value, RpcError>) -> Value {
    match result {
        Ok(r) => json!({"jsonrpc": "2.0", "result": r, "id": id}),
        Err((c, m)) => error(c, &m, Some(id)),
    }
}

fn request(v: &Value) -> Result<Request, Value> {
    let Some(method) = v.get("method").and_then(Value::as_str) else {
        return Err(error(code::INVALID_REQUEST, "invalid request - missing method", None));
    };
    let params = v.get("params").cloned().unwrap_or(Value::Null);
    if !matches!(params, Value::Null | Value::Array(_) | Value::Object(_)) || v.get("params") == Some(&Value::Null) {
        return Err(error(code::INVALID_REQUEST, "invalid request - params must be an array or object", None));
    }
    Ok(Request { method: method.to_string(), params, id: v.get("id").cloned() })
}

/// Parse a line (without its line ending); the error answer when it is not JSON.
pub fn parse(line: &str) -> Result<Line, Value> {
    let v: Value = serde_json::from_str(line)
        .map_err(|e| error(code::PARSE_ERROR, &format!("invalid JSON request: {e}"), None))?;
    Ok(match &v {
        Value::Array(items) => Line::Batch(items.iter().map(request).collect()),
        other => Line::Single(request(other)),
    })
}

/// The answer to a line that outgrew [`MAX_LINE`].
pub fn too_big() -> Value {
    error(code::INTERNAL_ERROR, "too big", None)
}

/// Reads lines of at most [`MAX_LINE`] bytes from a byte stream: a longer line is reported once
/// and skipped up to its newline, so a client can go on after it.
#[derive(Debug, Default)]
pub struct LineReader {
    buf: Vec<u8>,
    skipping: bool,
}

/// What [`LineReader::push`] found.
#[derive(Debug, PartialEq)]
pub enum Framed {
    /// A complete line (CR and LF removed; invalid UTF-8 replaced).
    Line(String),
    /// A line over the limit (answered "too big"; the rest of it is skipped).
    TooBig,
}

impl LineReader {
    /// Take bytes; the lines (and over-long lines) completed by them.
    pub fn push(&mut self, bytes: &[u8]) -> Vec<Framed> {
        let mut out = Vec::new();
        for &b in bytes {
            if b == b'\n' {
                if !std::mem::take(&mut self.skipping) {
                    let mut line = std::mem::take(&mut self.buf);
                    if line.last() == Some(&b'\r') {
                        line.pop();
                    }
                    out.push(Framed::Line(String::from_utf8_lossy(&line).into_owned()));
                }
                self.buf.clear();
                continue;
            }
            if self.skipping {
                continue;
            }
            if self.buf.len() >= MAX_LINE {
                self.buf.clear();
                self.skipping = true;
                out.push(Framed::TooBig);
                continue;
            }
            self.buf.push(b);
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn requests_by_position_and_by_name_notifications_and_errors() {
        let Ok(Line::Single(Ok(r))) = parse(r#"{"method":"dither","params":[10,false,{"pixels":1}],"id":3}"#) else {
            panic!()
        };
        assert_eq!(r.param(&["amount", "raOnly", "settle"], 0), Some(&json!(10)));
        let Ok(Line::Single(Ok(r))) = parse(r#"{"method":"dither","params":{"raOnly":true},"id":"a"}"#) else {
            panic!()
        };
        assert_eq!(r.param(&["amount", "raOnly"], 1), Some(&json!(true)));
        assert_eq!(r.id, Some(json!("a")));
        let Ok(Line::Single(Ok(r))) = parse(r#"{"method":"get_app_state"}"#) else { panic!() };
        assert_eq!(r.id, None, "a notification");
        let e = parse("{nope").unwrap_err();
        assert_eq!((e["error"]["code"].as_i64(), &e["id"]), (Some(-32700), &Value::Null));
        let Ok(Line::Single(Err(e))) = parse(r#"{"params":[],"id":1}"#) else { panic!() };
        assert_eq!(e["error"]["code"], -32600);
        let Ok(Line::Single(Err(e))) = parse(r#"{"method":"loop","params":5,"id":1}"#) else { panic!() };
        assert_eq!(e["error"]["code"], -32600);
        let Ok(Line::Batch(b)) = parse(r#"[{"method":"loop","id":1},{"id":2}]"#) else { panic!() };
        assert!(b[0].is_ok() && b[1].is_err());
    }

    #[test]
    fn lines_are_framed_with_a_limit_and_an_over_long_line_is_skipped_to_its_end() {
        let mut r = LineReader::default();
        assert_eq!(r.push(b"{\"a\":1}\r\n{\"b\""), [Framed::Line("{\"a\":1}".into())]);
        assert_eq!(r.push(b":2}\n"), [Framed::Line("{\"b\":2}".into())]);
        let long = vec![b'x'; 5000];
        let got = r.push(&long);
        assert_eq!(got, [Framed::TooBig], "reported once");
        assert_eq!(r.push(b"yyy\n{}\n"), [Framed::Line("{}".into())], "the rest of the long line is skipped");
        let exact = [vec![b'z'; MAX_LINE], b"\n".to_vec()].concat();
        assert!(matches!(&r.push(&exact)[..], [Framed::Line(l)] if l.len() == MAX_LINE));
    }
}
