//! The HTTP guard (service-contract.md "The HTTP surface is the lab's, not the web's"):
//! one tower layer in front of every route that keeps requests a foreign web page makes
//! the technician's browser send away from the table.
//!
//! In order, before any handler runs:
//! 0. A request carrying `Host`, `Origin`, `Content-Type`, `Sec-Fetch-Site` or
//!    `Authorization` more than once gets `400` naming the header.
//! 1. On a loopback listen address (or whenever `--allow-host` is given) an authority
//!    other than `localhost`, `127.0.0.1`, `[::1]` (any port) or an `--allow-host` name
//!    gets `403` (DNS rebinding), whatever the method and HTTP version: the `Host`
//!    header, HTTP/2's `:authority` and an absolute-form URI are each checked.
//! 2. A `POST`, `PUT`, `PATCH` or `DELETE` with `Sec-Fetch-Site: cross-site`, or with an
//!    `Origin` that is neither the station's own (`http://` + the `Host` it was addressed
//!    to; on loopback any loopback name with that port) nor an `--allow-origin` URL, gets
//!    `403`.
//! 3. Such a request with a `Content-Type` other than `application/json`, or with a body
//!    and no `Content-Type`, gets `415`. A body-less request without `Content-Type`
//!    (`curl -X POST …/abort`) passes.
//!
//! `POST /api/table/stop` passes all three whatever it carries: stopping the table is
//! never refused (the bearer token, when set, still applies).
//!
//! Every response (the refusals too) carries `X-Content-Type-Options: nosniff`,
//! `X-Frame-Options: DENY`, a `Content-Security-Policy` (same-origin scripts, styles,
//! fetches; `frame-ancestors 'none'`; no forms, no plugins) that the embedded page
//! satisfies, `Referrer-Policy: no-referrer` and `Cross-Origin-Resource-Policy:
//! same-origin`. Refusals use the station's error body `{"error": …, "field": null}`.
//! Requests without `Origin` (curl, Python) pass rule 2 unchanged.

use std::future::Future;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::Arc;
use std::task::{Context, Poll};

use axum::Json;
use axum::extract::Request;
use axum::http::{HeaderMap, HeaderValue, Method, StatusCode, Uri, header};
use axum::response::{IntoResponse, Response};
use tower::{Layer, Service};

use crate::config::{normalize_origin, split_host_port};

use crate::error::ErrorBody;

/// The page's Content-Security-Policy: everything from the station itself, nothing
/// inline, no framing, no plugins, no form submissions.
pub const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self'; \
     style-src 'self'; img-src 'self' data:; connect-src 'self'; object-src 'none'; \
     base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

/// What the guard allows beyond the station's own origin and host names.
#[derive(Debug, Clone, Default)]
pub struct GuardConfig {
    /// The `--listen` address: the `Host` rule applies when it is a loopback address.
    pub listen: Option<SocketAddr>,
    /// `--allow-origin` values, normalised (`scheme://host[:port]`, lower case).
    pub allow_origins: Vec<String>,
    /// `--allow-host` names, lower case, without port.
    pub allow_hosts: Vec<String>,
}

impl GuardConfig {
    pub fn from_config(c: &crate::Config) -> GuardConfig {
        GuardConfig {
            listen: Some(c.listen),
            allow_origins: c
                .allow_origin
                .iter()
                .filter_map(|o| normalize_origin(o).ok())
                .collect(),
            allow_hosts: c
                .allow_host
                .iter()
                .map(|h| h.trim().trim_end_matches('.').to_ascii_lowercase())
                .filter(|h| !h.is_empty())
                .collect(),
        }
    }

    fn host_rule_applies(&self) -> bool {
        self.listen.is_some_and(|l| l.ip().is_loopback()) || !self.allow_hosts.is_empty()
    }
}

fn is_loopback_name(host: &str) -> bool {
    matches!(
        host.trim_end_matches('.'),
        "localhost" | "127.0.0.1" | "[::1]"
    )
}

/// The tower layer (apply it outermost).
#[derive(Debug, Clone)]
pub struct GuardLayer {
    cfg: Arc<GuardConfig>,
}

impl GuardLayer {
    pub fn new(cfg: GuardConfig) -> Self {
        Self { cfg: Arc::new(cfg) }
    }
}

impl<S> Layer<S> for GuardLayer {
    type Service = Guard<S>;

    fn layer(&self, inner: S) -> Guard<S> {
        Guard {
            inner,
            cfg: self.cfg.clone(),
        }
    }
}

#[derive(Debug, Clone)]
pub struct Guard<S> {
    inner: S,
    cfg: Arc<GuardConfig>,
}

impl<S> Service<Request> for Guard<S>
where
    S: Service<Request, Response = Response> + Send + 'static,
    S::Future: Send + 'static,
{
    type Response = Response;
    type Error = S::Error;
    type Future = Pin<Box<dyn Future<Output = Result<Response, S::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, req: Request) -> Self::Future {
        if is_stop(req.method(), req.uri().path()) {
            // STOP is never refused here (only the bearer token, further in, applies).
            let fut = self.inner.call(req);
            return Box::pin(async move {
                let mut resp = fut.await?;
                secure_headers(resp.headers_mut());
                Ok(resp)
            });
        }
        // A body the headers do not announce (HTTP/2 needs neither Content-Length nor
        // Transfer-Encoding) is still a body: the stream itself says whether one follows.
        let unannounced_body = {
            use axum::body::HttpBody;
            let b = req.body();
            !b.is_end_stream() && b.size_hint().upper() != Some(0)
        };
        match check_request(
            &self.cfg,
            req.method(),
            req.uri(),
            req.headers(),
            unannounced_body,
        ) {
            Err((status, message)) => {
                tracing::warn!(
                    method = %req.method(),
                    path = req.uri().path(),
                    status = status.as_u16(),
                    "refused: {message}"
                );
                let mut resp = (
                    status,
                    Json(ErrorBody {
                        error: message,
                        field: None,
                    }),
                )
                    .into_response();
                secure_headers(resp.headers_mut());
                Box::pin(async move { Ok(resp) })
            }
            Ok(()) => {
                let fut = self.inner.call(req);
                Box::pin(async move {
                    let mut resp = fut.await?;
                    secure_headers(resp.headers_mut());
                    Ok(resp)
                })
            }
        }
    }
}

/// `POST /api/table/stop`: the one request the guard lets through whatever its
/// `Host`, `Origin`, `Sec-Fetch-Site`, `Content-Type` or body (service-contract.md
/// "STOP is never refused"): a foreign page can at worst stop the table.
pub fn is_stop(method: &Method, path: &str) -> bool {
    method == Method::POST && path == "/api/table/stop"
}

/// Adds the protective headers (keeping any a handler set itself).
pub fn secure_headers(h: &mut HeaderMap) {
    let set = |h: &mut HeaderMap, name: header::HeaderName, value: &'static str| {
        if !h.contains_key(&name) {
            h.insert(name, HeaderValue::from_static(value));
        }
    };
    set(h, header::X_CONTENT_TYPE_OPTIONS, "nosniff");
    set(h, header::X_FRAME_OPTIONS, "DENY");
    set(h, header::CONTENT_SECURITY_POLICY, CONTENT_SECURITY_POLICY);
    set(h, header::REFERRER_POLICY, "no-referrer");
    set(
        h,
        header::HeaderName::from_static("cross-origin-resource-policy"),
        "same-origin",
    );
}

/// The guard's decision for one request, from its headers alone.
pub fn check(
    cfg: &GuardConfig,
    method: &Method,
    h: &HeaderMap,
) -> Result<(), (StatusCode, String)> {
    check_request(cfg, method, &Uri::from_static("/"), h, false)
}

/// Headers a request may carry once only: with two, which one a check reads would
/// decide whether it passes.
const SINGLE_HEADERS: [&str; 5] = [
    "host",
    "origin",
    "content-type",
    "sec-fetch-site",
    "authorization",
];

/// Every authority the request names: the `Host` header, and the URI's authority
/// (HTTP/2 `:authority`, or an HTTP/1 absolute-form target), as (host, port).
fn authorities(uri: &Uri, h: &HeaderMap) -> Result<Vec<(String, Option<u16>)>, String> {
    let mut out = Vec::new();
    if let Some(a) = uri.authority() {
        let host = a.host().to_ascii_lowercase();
        // `http` gives an IPv6 literal with its brackets; keep that form.
        let host = if host.contains(':') && !host.starts_with('[') {
            format!("[{host}]")
        } else {
            host
        };
        let named = if a.as_str().contains('@') {
            // `user@host`: the name before `@` is no host; refuse it as written.
            a.as_str().to_ascii_lowercase()
        } else {
            host
        };
        out.push((named, a.port_u16()));
    }
    if let Some(v) = h.get(header::HOST) {
        match v.to_str() {
            Ok(s) => out.push(split_host_port(s)),
            Err(_) => return Err("the Host header is not readable text".into()),
        }
    }
    Ok(out)
}

/// As [`check`], knowing whether a body follows that no header announces.
fn check_request(
    cfg: &GuardConfig,
    method: &Method,
    uri: &Uri,
    h: &HeaderMap,
    unannounced_body: bool,
) -> Result<(), (StatusCode, String)> {
    let forbidden = |m: String| Err((StatusCode::FORBIDDEN, m));
    for name in SINGLE_HEADERS {
        if h.get_all(name).iter().nth(1).is_some() {
            return Err((
                StatusCode::BAD_REQUEST,
                format!("the {name} header appears more than once: send it once"),
            ));
        }
    }
    let all = match authorities(uri, h) {
        Ok(a) => a,
        Err(m) => return forbidden(m),
    };
    // The Origin rule compares with the authority the request is addressed to: the
    // URI's when it has one (RFC 9112 §3.2.2, RFC 9113 §8.3.1), else Host.
    let host = all.first().cloned();
    for (name, _) in all.iter().filter(|_| cfg.host_rule_applies()) {
        let bare = name.trim_end_matches('.');
        let listen_ip = cfg
            .listen
            .filter(|l| !l.ip().is_unspecified())
            .map(|l| match l.ip() {
                std::net::IpAddr::V6(ip) => format!("[{ip}]"),
                ip => ip.to_string(),
            });
        let ok = is_loopback_name(bare)
            || cfg.allow_hosts.iter().any(|a| a == bare)
            || listen_ip.as_deref() == Some(bare);
        if !ok {
            return forbidden(format!(
                "Host {bare:?} is not this station's (localhost, 127.0.0.1, [::1]); \
                 start the station with --allow-host {bare} to serve it under that name"
            ));
        }
    }
    let mutating = matches!(
        *method,
        Method::POST | Method::PUT | Method::PATCH | Method::DELETE
    );
    if !mutating {
        return Ok(());
    }
    if let Some(site) = h.get("sec-fetch-site")
        && site.as_bytes().eq_ignore_ascii_case(b"cross-site")
    {
        return forbidden(
            "cross-site request refused: only the station's own page may change it".into(),
        );
    }
    if let Some(origin) = h.get(header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("").trim();
        if !origin_allowed(cfg, origin, host.as_ref()) {
            return forbidden(format!(
                "request from origin {origin:?} refused: only the station's own page \
                 (or an --allow-origin URL) may change it"
            ));
        }
    }
    match h.get(header::CONTENT_TYPE) {
        Some(ct) => {
            let ct = ct.to_str().unwrap_or("");
            let essence = ct.split(';').next().unwrap_or("").trim();
            if !essence.eq_ignore_ascii_case("application/json") {
                return Err((
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    format!("Content-Type {ct:?} refused: the station takes application/json"),
                ));
            }
        }
        None => {
            let has_body = h
                .get(header::CONTENT_LENGTH)
                .and_then(|v| v.to_str().ok())
                .is_some_and(|v| v.trim() != "0")
                || h.contains_key(header::TRANSFER_ENCODING)
                || unannounced_body;
            if has_body {
                return Err((
                    StatusCode::UNSUPPORTED_MEDIA_TYPE,
                    "a request body needs Content-Type: application/json".into(),
                ));
            }
        }
    }
    Ok(())
}

fn origin_allowed(cfg: &GuardConfig, origin: &str, host: Option<&(String, Option<u16>)>) -> bool {
    let Ok(origin) = normalize_origin(origin) else {
        // `null` (sandboxed frames, file: pages) and anything unparsable.
        return false;
    };
    if cfg.allow_origins.contains(&origin) {
        return true;
    }
    let Some((host_name, host_port)) = host else {
        return false;
    };
    let Some(rest) = origin.strip_prefix("http://") else {
        return false;
    };
    let (o_name, o_port) = split_host_port(rest);
    let (o_port, h_port) = (o_port.unwrap_or(80), host_port.unwrap_or(80));
    if o_port != h_port {
        return false;
    }
    let o_bare = o_name.trim_end_matches('.');
    let h_bare = host_name.trim_end_matches('.');
    o_bare == h_bare || (is_loopback_name(o_bare) && is_loopback_name(h_bare))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(pairs: &[(&str, &str)]) -> HeaderMap {
        let mut h = HeaderMap::new();
        for (k, v) in pairs {
            h.insert(
                header::HeaderName::from_bytes(k.as_bytes()).unwrap(),
                HeaderValue::from_str(v).unwrap(),
            );
        }
        h
    }

    fn loopback() -> GuardConfig {
        GuardConfig {
            listen: Some("127.0.0.1:8080".parse().unwrap()),
            ..Default::default()
        }
    }

    #[test]
    fn origins_are_normalised() {
        assert_eq!(
            normalize_origin("HTTP://Lab.Example:80/").unwrap(),
            "http://lab.example"
        );
        assert_eq!(
            normalize_origin("https://x:8443").unwrap(),
            "https://x:8443"
        );
        assert!(normalize_origin("lab.example").is_err());
        assert!(normalize_origin("http://x/path").is_err());
        assert!(normalize_origin("null").is_err());
    }

    #[test]
    fn own_origin_passes_foreign_does_not() {
        let c = loopback();
        let post = Method::POST;
        let own = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "http://127.0.0.1:8080"),
        ]);
        assert!(check(&c, &post, &own).is_ok());
        let other_loopback = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "http://localhost:8080"),
        ]);
        assert!(check(&c, &post, &other_loopback).is_ok());
        let other_port = headers(&[
            ("host", "127.0.0.1:8080"),
            ("origin", "http://localhost:3000"),
        ]);
        assert_eq!(check(&c, &post, &other_port).unwrap_err().0, 403);
        let null = headers(&[("host", "127.0.0.1:8080"), ("origin", "null")]);
        assert_eq!(check(&c, &post, &null).unwrap_err().0, 403);
        let mut allowed = loopback();
        allowed.allow_origins = vec!["https://lims.lab".into()];
        let lims = headers(&[("host", "127.0.0.1:8080"), ("origin", "https://lims.lab")]);
        assert!(check(&allowed, &post, &lims).is_ok());
        // A GET from anywhere is fine (the browser's same-origin policy hides the answer).
        let get = headers(&[
            ("host", "localhost:8080"),
            ("origin", "http://evil.example"),
        ]);
        assert!(check(&c, &Method::GET, &get).is_ok());
    }

    #[test]
    fn rebinding_hosts_are_refused_on_loopback_only() {
        let h = headers(&[("host", "evil.example:8080")]);
        assert_eq!(check(&loopback(), &Method::GET, &h).unwrap_err().0, 403);
        let mut c = loopback();
        c.allow_hosts = vec!["evil.example".into()];
        assert!(check(&c, &Method::GET, &h).is_ok());
        let open = GuardConfig {
            listen: Some("0.0.0.0:8080".parse().unwrap()),
            ..Default::default()
        };
        assert!(check(&open, &Method::GET, &h).is_ok());
        let v6 = headers(&[("host", "[::1]:8080")]);
        assert!(check(&loopback(), &Method::GET, &v6).is_ok());
    }

    /// HTTP/2 needs neither Content-Length nor Transfer-Encoding: a body the headers do
    /// not announce is refused all the same; a body-less POST still passes.
    #[tokio::test]
    async fn an_unannounced_body_without_content_type_is_415() {
        use axum::body::Body;
        use tower::ServiceExt;
        let app = axum::Router::new()
            .route("/x", axum::routing::post(|| async { "reached" }))
            .layer(GuardLayer::new(loopback()));
        let post = |body: Body| {
            axum::http::Request::post("/x")
                .header("host", "localhost")
                .body(body)
                .unwrap()
        };
        let chunks = futures::stream::iter([Ok::<_, std::io::Error>("{}".to_string())]);
        let resp = app
            .clone()
            .oneshot(post(Body::from_stream(chunks)))
            .await
            .unwrap();
        assert_eq!(resp.status(), StatusCode::UNSUPPORTED_MEDIA_TYPE);
        let resp = app.oneshot(post(Body::empty())).await.unwrap();
        assert_eq!(resp.status(), StatusCode::OK);
    }

    #[test]
    fn every_authority_is_checked_and_duplicates_refused() {
        let c = loopback();
        let get = Method::GET;
        let check_uri = |uri: &'static str, h: &HeaderMap| {
            check_request(&c, &get, &Uri::from_static(uri), h, false)
        };
        // HTTP/2: `:authority` only (no Host header).
        let none = HeaderMap::new();
        assert_eq!(
            check_uri("http://evil.example:8080/api/station", &none)
                .unwrap_err()
                .0,
            403
        );
        assert!(check_uri("http://localhost:8080/api/station", &none).is_ok());
        assert!(check_uri("http://[::1]:8080/api/station", &none).is_ok());
        // Absolute-form with a loopback Host: the URI's authority is checked too.
        let lo = headers(&[("host", "localhost:8080")]);
        assert_eq!(
            check_uri("http://evil.example:8080/", &lo).unwrap_err().0,
            403
        );
        assert_eq!(
            check_uri("http://localhost@evil.example/", &none)
                .unwrap_err()
                .0,
            403
        );
        // Duplicated security headers: 400 naming the header.
        for name in SINGLE_HEADERS {
            let mut h = headers(&[("host", "localhost:8080")]);
            h.append(
                header::HeaderName::from_static(name),
                HeaderValue::from_static("a"),
            );
            h.append(
                header::HeaderName::from_static(name),
                HeaderValue::from_static("b"),
            );
            let (status, m) = check(&c, &Method::POST, &h).unwrap_err();
            assert_eq!(status, 400, "{name}");
            assert!(m.contains(name), "{m}");
        }
    }

    #[test]
    fn content_types() {
        let c = loopback();
        let post = Method::POST;
        let form = headers(&[
            ("host", "localhost"),
            ("content-type", "application/x-www-form-urlencoded"),
            ("content-length", "0"),
        ]);
        assert_eq!(check(&c, &post, &form).unwrap_err().0, 415);
        let bare_body = headers(&[("host", "localhost"), ("content-length", "2")]);
        assert_eq!(check(&c, &post, &bare_body).unwrap_err().0, 415);
        let empty = headers(&[("host", "localhost"), ("content-length", "0")]);
        assert!(check(&c, &post, &empty).is_ok());
        let json = headers(&[
            ("host", "localhost"),
            ("content-type", "Application/JSON; charset=utf-8"),
        ]);
        assert!(check(&c, &post, &json).is_ok());
    }
}
