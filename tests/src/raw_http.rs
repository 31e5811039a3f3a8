//! One HTTP/1.1 request written byte for byte on its own connection, for the tests that
//! send what a well-behaved client never would (duplicated headers, foreign `Host`s,
//! bodies of the wrong type).

use std::time::Duration;

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

/// What the station answered to a raw request.
#[derive(Debug, Clone)]
pub struct RawReply {
    pub status: u16,
    /// The header lines, names lower-cased, values trimmed, in order.
    pub headers: Vec<(String, String)>,
    pub body: String,
}

/// The first of `headers` named `name` (lower-case).
pub fn header<'a>(headers: &'a [(String, String)], name: &str) -> Option<&'a str> {
    headers
        .iter()
        .find(|(k, _)| k == name)
        .map(|(_, v)| v.as_str())
}

/// Sends `request` (a whole HTTP/1.1 request, `Connection: close` among its headers) to
/// the station at `base` (`http://host:port`) and reads the reply to the end (30 s).
pub async fn raw_request(base: &str, request: impl AsRef<[u8]>) -> RawReply {
    let mut s = TcpStream::connect(base.trim_start_matches("http://"))
        .await
        .unwrap();
    s.write_all(request.as_ref()).await.unwrap();
    let mut buf = Vec::new();
    tokio::time::timeout(Duration::from_secs(30), s.read_to_end(&mut buf))
        .await
        .expect("the station answers")
        .unwrap();
    let text = String::from_utf8_lossy(&buf).to_string();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or((&text, ""));
    let mut lines = head.lines();
    let status = lines
        .next()
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let headers = lines
        .filter_map(|l| l.split_once(':'))
        .map(|(k, v)| (k.trim().to_ascii_lowercase(), v.trim().to_string()))
        .collect();
    RawReply {
        status,
        headers,
        body: body.to_string(),
    }
}

/// [`raw_request`]'s status and body.
pub async fn raw(base: &str, request: impl AsRef<[u8]>) -> (u16, String) {
    let r = raw_request(base, request).await;
    (r.status, r.body)
}
