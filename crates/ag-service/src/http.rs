//! A small HTTP/1.1 server for the control API, with the bounds a service on a telescope needs:
//! at most [`Limits::connections`] requests in flight (one thread each; the next connection gets
//! a 503 at once), the request head within [`Limits::head_bytes`] and read within
//! [`Limits::read_deadline`] of the connection (a client that sends nothing, or one byte a
//! second, loses its slot), the body within [`Limits::body_bytes`], and the answer written within
//! the same deadline (a client that does not read it is dropped).
//!
//! Why our own: tiny_http, used before, has no connection bound and no read deadline: every
//! idle connection held a thread for as long as the client liked. The parsing is `httparse`
//! (hyper's parser, already in the tree through tungstenite). One request per connection
//! (`Connection: close`): a slot is held only while a request is served, and on loopback a
//! new connection costs well under a millisecond. A WebSocket upgrade hands the socket to the
//! caller, outside this bound (the event stream has its own).

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

/// What one client can make the server hold.
#[derive(Debug, Clone, Copy)]
pub struct Limits {
    /// Requests being read or served at once.
    pub connections: usize,
    /// Largest request head (request line and headers), bytes.
    pub head_bytes: usize,
    /// Largest body, bytes.
    pub body_bytes: usize,
    /// From the connection to the whole request read; also the bound on writing the answer.
    pub read_deadline: Duration,
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            connections: 256,
            head_bytes: 16 * 1024,
            body_bytes: 64 * 1024,
            read_deadline: Duration::from_secs(10),
        }
    }
}

/// One request, read whole.
pub struct Request {
    /// `GET`, `POST`, ... as sent, upper case.
    pub method: String,
    /// The target: path and query.
    pub url: String,
    headers: Vec<(String, String)>,
    /// The body (`Content-Length` bytes).
    pub body: Vec<u8>,
    stream: TcpStream,
}

impl Request {
    /// A header's value (name compared without case).
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str())
    }

    /// Answer and close.
    pub fn respond(mut self, status: u16, headers: &[(&str, &str)], body: &[u8]) {
        let _ = write_response(&mut self.stream, status, headers, body);
        let _ = self.stream.flush();
        let _ = self.stream.shutdown(std::net::Shutdown::Write);
    }

    /// Answer `101 Switching Protocols` with these headers and hand over the socket (no
    /// deadline on it any more).
    pub fn upgrade(mut self, headers: &[(&str, &str)]) -> std::io::Result<TcpStream> {
        let mut head = String::from("HTTP/1.1 101 Switching Protocols\r\n");
        for (k, v) in headers {
            head.push_str(&format!("{k}: {v}\r\n"));
        }
        head.push_str("\r\n");
        self.stream.write_all(head.as_bytes())?;
        self.stream.set_read_timeout(None)?;
        self.stream.set_write_timeout(None)?;
        Ok(self.stream)
    }
}

fn reason(status: u16) -> &'static str {
    match status {
        100 => "Continue",
        200 => "OK",
        201 => "Created",
        202 => "Accepted",
        400 => "Bad Request",
        401 => "Unauthorized",
        404 => "Not Found",
        405 => "Method Not Allowed",
        408 => "Request Timeout",
        409 => "Conflict",
        411 => "Length Required",
        413 => "Content Too Large",
        431 => "Request Header Fields Too Large",
        500 => "Internal Server Error",
        503 => "Service Unavailable",
        _ => "",
    }
}

fn write_response(s: &mut TcpStream, status: u16, headers: &[(&str, &str)], body: &[u8]) -> std::io::Result<()> {
    let mut head =
        format!("HTTP/1.1 {status} {}\r\nContent-Length: {}\r\nConnection: close\r\n", reason(status), body.len());
    for (k, v) in headers {
        head.push_str(&format!("{k}: {v}\r\n"));
    }
    head.push_str("\r\n");
    s.write_all(head.as_bytes())?;
    s.write_all(body)
}

fn refuse(s: &mut TcpStream, status: u16, msg: &str) {
    let mut body = serde_json::json!({"error": msg});
    if matches!(status, 411 | 413) {
        body["field"] = "body".into();
    }
    let body = body.to_string();
    let _ = write_response(s, status, &[("Content-Type", "application/json")], body.as_bytes());
    let _ = s.flush();
}

/// How much of a body that is too large is read (and dropped) before the 413 is sent.
const DRAIN_BYTES: usize = 1 << 20;

/// Why a request could not be read (answered with the status, if the client is still there).
struct Refusal(u16, String);

fn read_request(stream: &mut TcpStream, limits: &Limits) -> Result<Request, Refusal> {
    let deadline = Instant::now() + limits.read_deadline;
    let timed_out = || Refusal(408, format!("the request was not sent within {} s", limits.read_deadline.as_secs()));
    let mut buf = Vec::with_capacity(1024);
    let mut chunk = [0u8; 4096];
    let head_end = loop {
        if let Some(p) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break p + 4;
        }
        if buf.len() > limits.head_bytes {
            return Err(Refusal(431, format!("the request head is over {} bytes", limits.head_bytes)));
        }
        let n = read_until(stream, &mut chunk, deadline).map_err(|_| timed_out())?;
        if n == 0 {
            return Err(Refusal(400, "the connection closed before the request head ended".into()));
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    if head_end > limits.head_bytes {
        return Err(Refusal(431, format!("the request head is over {} bytes", limits.head_bytes)));
    }
    let mut parsed_headers = [httparse::EMPTY_HEADER; 64];
    let mut parsed = httparse::Request::new(&mut parsed_headers);
    match parsed.parse(&buf[..head_end]) {
        Ok(httparse::Status::Complete(_)) => {}
        Ok(httparse::Status::Partial) => return Err(Refusal(400, "the request head is incomplete".into())),
        Err(e) => return Err(Refusal(400, format!("not an HTTP request: {e}"))),
    }
    let method = parsed.method.unwrap_or("").to_ascii_uppercase();
    let url = parsed.path.unwrap_or("").to_string();
    let headers: Vec<(String, String)> = parsed
        .headers
        .iter()
        .map(|h| (h.name.to_string(), String::from_utf8_lossy(h.value).trim().to_string()))
        .collect();
    let find = |name: &str| headers.iter().find(|(k, _)| k.eq_ignore_ascii_case(name)).map(|(_, v)| v.as_str());
    if find("Transfer-Encoding").is_some() {
        return Err(Refusal(411, "chunked bodies are not accepted: send Content-Length".into()));
    }
    let length = match find("Content-Length") {
        None => 0,
        Some(v) => v.parse::<usize>().map_err(|_| Refusal(400, format!("Content-Length {v:?} is not a length")))?,
    };
    if length > limits.body_bytes {
        // Read what was sent (up to a bound) so the client, still writing, gets the answer
        // rather than a reset connection.
        let mut left = (length - (buf.len() - head_end)).min(DRAIN_BYTES);
        while left > 0 {
            match read_until(stream, &mut chunk[..left.min(4096)], deadline) {
                Ok(n) if n > 0 => left -= n,
                _ => break,
            }
        }
        return Err(Refusal(413, format!("the body is over {} bytes", limits.body_bytes)));
    }
    if length > 0 && find("Expect").is_some_and(|v| v.eq_ignore_ascii_case("100-continue")) {
        stream.write_all(b"HTTP/1.1 100 Continue\r\n\r\n").map_err(|_| timed_out())?;
    }
    let mut body = buf[head_end..].to_vec();
    body.truncate(length);
    while body.len() < length {
        let want = (length - body.len()).min(chunk.len());
        let n = read_until(stream, &mut chunk[..want], deadline).map_err(|_| timed_out())?;
        if n == 0 {
            return Err(Refusal(400, format!("the body ended after {} of {length} bytes", body.len())));
        }
        body.extend_from_slice(&chunk[..n]);
    }
    let stream = stream.try_clone().map_err(|e| Refusal(500, e.to_string()))?;
    Ok(Request { method, url, headers, body, stream })
}

/// One read, given at most what is left until `deadline`.
fn read_until(stream: &mut TcpStream, buf: &mut [u8], deadline: Instant) -> std::io::Result<usize> {
    let left = deadline.saturating_duration_since(Instant::now());
    if left.is_zero() {
        return Err(std::io::ErrorKind::TimedOut.into());
    }
    stream.set_read_timeout(Some(left))?;
    stream.read(buf)
}

/// A listening server: an accept thread and a thread per request in flight.
pub struct Server {
    /// Where it listens.
    pub addr: SocketAddr,
    closing: Arc<AtomicBool>,
    accept: Option<std::thread::JoinHandle<()>>,
}

impl Server {
    /// Bind `addr` and serve each request with `handle` until [`Server::stop`].
    pub fn start<H>(addr: &str, limits: Limits, handle: H) -> std::io::Result<Server>
    where
        H: Fn(Request) + Send + Sync + 'static,
    {
        Server::serve(TcpListener::bind(addr)?, limits, handle)
    }

    /// Serve on a socket already bound.
    pub fn serve<H>(listener: TcpListener, limits: Limits, handle: H) -> std::io::Result<Server>
    where
        H: Fn(Request) + Send + Sync + 'static,
    {
        let addr = listener.local_addr()?;
        let closing = Arc::new(AtomicBool::new(false));
        let c = closing.clone();
        let handle = Arc::new(handle);
        let accept = std::thread::Builder::new()
            .name("ag-http-accept".into())
            .spawn(move || accept_loop(listener, limits, &c, handle))?;
        Ok(Server { addr, closing, accept: Some(accept) })
    }

    /// Stop accepting and close the listening socket (requests in flight finish on their own).
    pub fn stop(mut self) {
        self.closing.store(true, Ordering::SeqCst);
        // Wake the accept loop.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_secs(1));
        if let Some(a) = self.accept.take() {
            let _ = a.join();
        }
    }
}

fn accept_loop<H>(listener: TcpListener, limits: Limits, closing: &AtomicBool, handle: Arc<H>)
where
    H: Fn(Request) + Send + Sync + 'static,
{
    let in_flight = Arc::new(AtomicUsize::new(0));
    for conn in listener.incoming() {
        if closing.load(Ordering::SeqCst) {
            break;
        }
        let Ok(mut stream) = conn else {
            // Out of descriptors, say: wait a little rather than spin.
            std::thread::sleep(Duration::from_millis(50));
            continue;
        };
        let _ = stream.set_write_timeout(Some(limits.read_deadline));
        let _ = stream.set_nodelay(true);
        if in_flight.fetch_add(1, Ordering::SeqCst) >= limits.connections {
            in_flight.fetch_sub(1, Ordering::SeqCst);
            let _ = stream.set_write_timeout(Some(Duration::from_millis(200)));
            refuse(&mut stream, 503, &format!("at most {} requests at once", limits.connections));
            continue;
        }
        let (count, handle) = (in_flight.clone(), handle.clone());
        let spawned = std::thread::Builder::new().name("ag-http".into()).spawn(move || {
            match read_request(&mut stream, &limits) {
                Ok(req) => handle(req),
                Err(Refusal(status, msg)) => refuse(&mut stream, status, &msg),
            }
            count.fetch_sub(1, Ordering::SeqCst);
        });
        if spawned.is_err() {
            in_flight.fetch_sub(1, Ordering::SeqCst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn echo_server(limits: Limits) -> Server {
        Server::start("127.0.0.1:0", limits, |req: Request| {
            let body = format!("{} {} {}", req.method, req.url, String::from_utf8_lossy(&req.body));
            req.respond(200, &[], body.as_bytes())
        })
        .unwrap()
    }

    fn exchange(addr: SocketAddr, sent: &[u8]) -> String {
        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(sent).unwrap();
        let mut out = String::new();
        let _ = s.read_to_string(&mut out);
        out
    }

    #[test]
    fn a_request_with_a_body_is_read_whole_and_answered() {
        let server = echo_server(Limits::default());
        let out = exchange(server.addr, b"POST /x?a=1 HTTP/1.1\r\nHost: h\r\nContent-Length: 5\r\n\r\nhello");
        assert!(out.starts_with("HTTP/1.1 200 OK\r\n"), "{out}");
        assert!(out.ends_with("POST /x?a=1 hello"), "{out}");
        server.stop();
    }

    #[test]
    fn bad_heads_bodies_and_sizes_are_answered_by_name() {
        let limits = Limits { body_bytes: 10, head_bytes: 200, ..Limits::default() };
        let server = echo_server(limits);
        let cases: [(&[u8], &str); 5] = [
            (b"GET / HTTP/1.1\r\nContent-Length: 11\r\n\r\n", "413"),
            (b"GET / HTTP/1.1\r\nContent-Length: x\r\n\r\n", "is not a length"),
            (b"GET / HTTP/1.1\r\nTransfer-Encoding: chunked\r\n\r\n", "411"),
            (b"\x00\x01garbage\r\n\r\n", "not an HTTP request"),
            (b"POST / HTTP/1.1\r\nContent-Length: 9\r\n\r\nabc", "the body ended after 3 of 9"),
        ];
        for (sent, expect) in cases {
            let mut s = TcpStream::connect(server.addr).unwrap();
            s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            s.write_all(sent).unwrap();
            s.shutdown(std::net::Shutdown::Write).unwrap();
            let mut out = String::new();
            let _ = s.read_to_string(&mut out);
            assert!(out.contains(expect), "{:?}: {out}", String::from_utf8_lossy(sent));
        }
        let long = format!("GET /{} HTTP/1.1\r\n\r\n", "a".repeat(500));
        assert!(exchange(server.addr, long.as_bytes()).contains("431"));
        server.stop();
    }

    #[test]
    fn idle_clients_lose_their_slot_at_the_deadline_and_never_block_others() {
        let limits = Limits { connections: 8, read_deadline: Duration::from_millis(600), ..Limits::default() };
        let server = echo_server(limits);
        // Eight clients connect and send nothing: every slot is held.
        let idle: Vec<TcpStream> = (0..8).map(|_| TcpStream::connect(server.addr).unwrap()).collect();
        std::thread::sleep(Duration::from_millis(100));
        let full = exchange(server.addr, b"GET /a HTTP/1.1\r\n\r\n");
        assert!(full.starts_with("HTTP/1.1 503"), "a ninth client is told at once: {full}");
        // At the deadline each idle client is answered 408 and its slot freed.
        for mut s in idle {
            s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
            let mut out = String::new();
            let _ = s.read_to_string(&mut out);
            assert!(out.starts_with("HTTP/1.1 408"), "{out}");
        }
        std::thread::sleep(Duration::from_millis(50));
        assert!(exchange(server.addr, b"GET /b HTTP/1.1\r\n\r\n").ends_with("GET /b "));
        // A client trickling its head a byte at a time is cut at the deadline too.
        let mut slow = TcpStream::connect(server.addr).unwrap();
        let t0 = Instant::now();
        let mut cut = false;
        for b in b"GET /slow HTTP/1.1\r\nX: ".iter().cycle().take(100) {
            if slow.write_all(&[*b]).is_err() {
                cut = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        let mut out = String::new();
        slow.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        let _ = slow.read_to_string(&mut out);
        assert!(cut || out.starts_with("HTTP/1.1 408"), "{out}");
        assert!(t0.elapsed() < Duration::from_secs(6));
        server.stop();
    }

    #[test]
    fn expect_continue_is_answered_before_the_body() {
        let server = echo_server(Limits::default());
        let mut s = TcpStream::connect(server.addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(b"POST /c HTTP/1.1\r\nContent-Length: 2\r\nExpect: 100-continue\r\n\r\n").unwrap();
        let mut first = [0u8; 25];
        s.read_exact(&mut first).unwrap();
        assert_eq!(&first, b"HTTP/1.1 100 Continue\r\n\r\n");
        s.write_all(b"ok").unwrap();
        let mut out = String::new();
        let _ = s.read_to_string(&mut out);
        assert!(out.ends_with("POST /c ok"), "{out}");
        server.stop();
    }

    #[test]
    fn a_stopped_server_frees_its_address() {
        let server = echo_server(Limits::default());
        let addr = server.addr;
        server.stop();
        TcpListener::bind(addr).expect("the address is free again");
    }
}
