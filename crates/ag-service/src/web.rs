//! The operator's display: a page served by the service itself (`/`), fed by the service's own
//! API and event stream. Hand-written canvas code (`web/app.js`), embedded in the binary: no
//! CDN, no build step, no front-end dependency (see `web/README.md` for why).

/// The page and its assets: (body, content type) for a path, if it is one of them.
pub fn asset(path: &str) -> Option<(&'static str, &'static str)> {
    Some(match path {
        "/" | "/index.html" => (include_str!("../web/index.html"), "text/html; charset=utf-8"),
        "/ui/app.js" => (include_str!("../web/app.js"), "text/javascript; charset=utf-8"),
        "/ui/style.css" => (include_str!("../web/style.css"), "text/css; charset=utf-8"),
        _ => return None,
    })
}
