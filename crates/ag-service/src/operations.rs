//! Long operations: each accepted command gets an operation id at once; its completion or
//! failure arrives later as an `operation_done` or `operation_failed` event carrying that id.
//!
//! What ends an operation is read off the service's own event stream (state changes, settling,
//! the OB's end), so this module knows nothing of the engine: acquire is done when the AG has
//! acquired (it fails if the OB ends first); start guiding and dither are done when guiding has
//! settled again (they fail when settling times out); pause and resume when the state says so;
//! stop and abort when the OB has ended; settings at once. Whatever is still pending when the OB
//! ends fails, naming how it ended.

use serde_json::{json, Value};

/// What ends an operation.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Until {
    /// The AG has acquired (state acquired or guiding).
    Acquired,
    /// Guiding has settled (the next `settle_done`).
    Settled,
    /// The state is paused.
    Paused,
    /// The state has left paused.
    Resumed,
    /// The OB has ended.
    ObEnd,
    /// Done when accepted.
    Now,
    /// Ended by its own result event (focus runs, calibrations): `operation_result`.
    Result,
}

impl Until {
    /// What ends an engine command's operation.
    pub fn of_command(name: &str) -> Until {
        match name {
            "start_guiding" | "dither" => Until::Settled,
            "pause" => Until::Paused,
            "resume" => Until::Resumed,
            "stop" | "abort" => Until::ObEnd,
            _ => Until::Now,
        }
    }
}

/// One operation in flight.
#[derive(Debug, Clone, PartialEq)]
struct Operation {
    id: u64,
    name: String,
    until: Until,
}

/// The operations in flight, and the ids given.
#[derive(Debug, Default)]
pub struct Operations {
    next: u64,
    pending: Vec<Operation>,
}

impl Operations {
    /// Begin an operation: its id, and the event to emit now when it is done at once.
    pub fn begin(&mut self, name: &str, until: Until) -> (u64, Option<Value>) {
        self.next += 1;
        let id = self.next;
        if until == Until::Now {
            return (id, Some(json!({"kind": "operation_done", "operation": id, "name": name})));
        }
        self.pending.push(Operation { id, name: name.to_string(), until });
        (id, None)
    }

    /// Operations still in flight (id, name).
    pub fn pending(&self) -> Vec<(u64, &str)> {
        self.pending.iter().map(|o| (o.id, o.name.as_str())).collect()
    }

    /// The events that an emitted event ends operations with (done or failed).
    pub fn observe(&mut self, event: &Value) -> Vec<Value> {
        let kind = event["kind"].as_str().unwrap_or("");
        let to = event["to"].as_str().unwrap_or("");
        let from = event["from"].as_str().unwrap_or("");
        let ob_end = matches!(kind, "ob_finished" | "ob_failed");
        let how = match kind {
            "ob_failed" => format!("the OB failed: {}", event["error"].as_str().unwrap_or("?")),
            _ => format!("the OB ended ({})", event["outcome"]["state"].as_str().unwrap_or("done")),
        };
        let mut out = Vec::new();
        self.pending.retain(|op| {
            let verdict: Option<Result<(), String>> = match op.until {
                Until::Acquired if kind == "state_changed" && matches!(to, "acquired" | "guiding") => Some(Ok(())),
                Until::Settled if kind == "settle_done" => match event["status"].as_i64() {
                    Some(0) => Some(Ok(())),
                    _ => Some(Err(event["error"].as_str().unwrap_or("not settled").to_string())),
                },
                Until::Paused if kind == "state_changed" && to == "paused" => Some(Ok(())),
                Until::Resumed if kind == "state_changed" && from == "paused" => Some(Ok(())),
                Until::Result if kind == "operation_result" && event["operation"] == op.id => {
                    match event["error"].as_str() {
                        None => Some(Ok(())),
                        Some(e) => Some(Err(e.to_string())),
                    }
                }
                Until::ObEnd if ob_end => Some(Ok(())),
                _ if ob_end && op.until != Until::Result => Some(Err(how.clone())),
                _ => None,
            };
            match verdict {
                None => true,
                Some(Ok(())) => {
                    out.push(json!({"kind": "operation_done", "operation": op.id, "name": op.name}));
                    false
                }
                Some(Err(e)) => {
                    out.push(json!({"kind": "operation_failed", "operation": op.id, "name": op.name, "error": e}));
                    false
                }
            }
        });
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(from: &str, to: &str) -> Value {
        json!({"kind": "state_changed", "from": from, "to": to, "reason": "test"})
    }

    #[test]
    fn each_operation_ends_on_its_own_event_and_pending_ones_fail_with_the_ob() {
        let mut ops = Operations::default();
        let (acq, now) = ops.begin("acquire", Until::Acquired);
        assert!(now.is_none());
        let (set, now) = ops.begin("set_exposure", Until::Now);
        assert_eq!(now.unwrap()["operation"], set);
        assert!(ops.observe(&state("preparing", "acquiring")).is_empty());
        let done = ops.observe(&state("acquiring", "guiding"));
        assert_eq!(done, [json!({"kind": "operation_done", "operation": acq, "name": "acquire"})]);
        let (dither, _) = ops.begin("dither", Until::of_command("dither"));
        let failed = ops.observe(&json!({"kind": "settle_done", "status": 1, "error": "not settled within 60 s"}));
        assert_eq!(failed[0]["operation"], dither);
        assert_eq!(failed[0]["kind"], "operation_failed");
        assert_eq!(failed[0]["error"], "not settled within 60 s");
        let (pause, _) = ops.begin("pause", Until::of_command("pause"));
        let (stop, _) = ops.begin("stop", Until::of_command("stop"));
        assert_eq!(ops.pending().len(), 2);
        let end = ops.observe(&json!({"kind": "ob_finished", "outcome": {"state": "done"}}));
        assert_eq!(end.len(), 2);
        let by_id = |id| end.iter().find(|e| e["operation"] == id).unwrap().clone();
        assert_eq!(by_id(pause)["kind"], "operation_failed", "the OB ended before the pause took effect");
        assert_eq!(by_id(pause)["error"], "the OB ended (done)");
        assert_eq!(by_id(stop)["kind"], "operation_done");
        assert!(ops.pending().is_empty());
        // An operation with its own result ignores the OB's end and waits for its result.
        let (focus, _) = ops.begin("focus", Until::Result);
        assert!(ops.observe(&json!({"kind": "ob_failed", "error": "x"})).is_empty());
        let r = ops.observe(&json!({"kind": "operation_result", "operation": focus + 1}));
        assert!(r.is_empty(), "another operation's result");
        let r = ops.observe(&json!({"kind": "operation_result", "operation": focus, "error": "no stars"}));
        assert_eq!(r[0]["kind"], "operation_failed");
    }
}
