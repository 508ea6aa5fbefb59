//! The AG's control API as the sequencer sees it: JSON requests, the events since a sequence
//! number by long poll.

use std::time::Duration;

use serde_json::Value;

use crate::{OcsError, Result};

/// A client of one AG service.
pub struct Client {
    base: String,
    token: Option<String>,
    agent: ureq::Agent,
}

/// An answer: HTTP status and JSON body (4xx and 5xx included: they are answers too).
#[derive(Debug, Clone)]
pub struct Answer {
    /// HTTP status.
    pub code: u16,
    /// The body.
    pub body: Value,
}

impl Answer {
    /// The answer's error text, for a line of output.
    pub fn why(&self) -> String {
        let e = self.body["error"].as_str().unwrap_or("?");
        match self.body["state"].as_str() {
            Some(s) => format!("HTTP {} ({e}; state {s})", self.code),
            None => format!("HTTP {} ({e})", self.code),
        }
    }
}

impl Client {
    /// A client of the service at `base` (`http://HOST:PORT`), with the bearer token if any.
    pub fn new(base: &str, token: Option<String>) -> Client {
        let agent = ureq::AgentBuilder::new().timeout(Duration::from_secs(30)).build();
        Client { base: base.trim_end_matches('/').to_string(), token, agent }
    }

    fn send(&self, method: &str, path: &str, body: Option<&Value>) -> Result<Answer> {
        let url = format!("{}{path}", self.base);
        let mut req = self.agent.request(method, &url);
        if let Some(t) = &self.token {
            req = req.set("Authorization", &format!("Bearer {t}"));
        }
        let r = match body {
            Some(b) => req.set("Content-Type", "application/json").send_string(&b.to_string()),
            None => req.call(),
        };
        let resp = match r {
            Ok(r) => r,
            Err(ureq::Error::Status(_, r)) => r,
            Err(e) => return Err(OcsError::Api(format!("{method} {url}: {e}"))),
        };
        let code = resp.status();
        let text = resp.into_string().map_err(|e| OcsError::Api(format!("{method} {url}: reading the answer: {e}")))?;
        let body = serde_json::from_str(&text)
            .map_err(|e| OcsError::Api(format!("{method} {url}: HTTP {code}, not JSON ({e}): {text:.200}")))?;
        Ok(Answer { code, body })
    }

    /// POST a JSON body.
    pub fn post(&self, path: &str, body: &Value) -> Result<Answer> {
        self.send("POST", path, Some(body))
    }

    /// GET.
    pub fn get(&self, path: &str) -> Result<Answer> {
        self.send("GET", path, None)
    }

    /// Events after `since` (waiting up to a second for one).
    pub fn events(&self, since: u64) -> Result<Vec<Value>> {
        let a = self.get(&format!("/api/v1/events?since={since}"))?;
        if a.code != 200 {
            return Err(OcsError::Api(format!("events: {}", a.why())));
        }
        if a.body["lost"] == true {
            return Err(OcsError::Api(format!("events after {since} are no longer kept by the AG")));
        }
        Ok(a.body["events"].as_array().cloned().unwrap_or_default())
    }
}
