//! Line noise that reached the station before a command (a fragment without its
//! terminator, an over-long burst, stray complete lines) is discarded before the command
//! is sent, so the command's reply is read clean.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use table_driver::table;
use tokio::io::{
    AsyncBufReadExt, AsyncRead, AsyncWrite, AsyncWriteExt, BufReader, DuplexStream, ReadBuf,
};

/// The station's end of the line, counting the bytes the client has read off it.
struct Counted {
    io: DuplexStream,
    read: Arc<AtomicUsize>,
}

impl AsyncRead for Counted {
    fn poll_read(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<std::io::Result<()>> {
        let before = buf.filled().len();
        let r = Pin::new(&mut self.io).poll_read(cx, buf);
        let n = buf.filled().len() - before;
        self.read.fetch_add(n, Ordering::SeqCst);
        r
    }
}

impl AsyncWrite for Counted {
    fn poll_write(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<std::io::Result<usize>> {
        Pin::new(&mut self.io).poll_write(cx, buf)
    }
    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_flush(cx)
    }
    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<std::io::Result<()>> {
        Pin::new(&mut self.io).poll_shutdown(cx)
    }
}

/// A client on a fresh line, and a counter of the bytes it has read off it.
fn client_on_line() -> (table::TableHandle, Arc<AtomicUsize>, DuplexStream) {
    let (station, device) = tokio::io::duplex(4096);
    let read = Arc::new(AtomicUsize::new(0));
    let io = Counted {
        io: station,
        read: read.clone(),
    };
    let (table, _task) = table::spawn(io);
    (table, read, device)
}

/// Waits (deadline 10 s) until the idle client has read `n` bytes of noise off the
/// line, so the command that follows meets noise the client already holds.
async fn until_read(read: &AtomicUsize, n: usize) {
    let deadline = Instant::now() + Duration::from_secs(10);
    while read.load(Ordering::SeqCst) < n {
        assert!(
            Instant::now() < deadline,
            "the client read {} of {n} bytes of noise within 10 s",
            read.load(Ordering::SeqCst)
        );
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// A minimal controller: answers each `*IDN?` line with an identity.
async fn controller(io: DuplexStream) {
    let (r, mut w) = tokio::io::split(io);
    let mut lines = BufReader::new(r).lines();
    while let Ok(Some(line)) = lines.next_line().await {
        let reply = if line.trim() == "*IDN?" {
            "%ACME,T3,0042,2.1\n".to_string()
        } else {
            "!1,UNKNOWN COMMAND\n".to_string()
        };
        if w.write_all(reply.as_bytes()).await.is_err() {
            break;
        }
    }
}

#[tokio::test]
async fn noise_before_a_command_does_not_spoil_its_reply() {
    let (table, read, device) = client_on_line();
    let (dev_r, mut dev_w) = tokio::io::split(device);
    // Noise while the line is idle: a stray line, then a fragment without terminator.
    let noise = b"~~\x1b[0mnoise\n#~ @@ garbage";
    dev_w.write_all(noise).await.unwrap();
    dev_w.flush().await.unwrap();
    until_read(&read, noise.len()).await;
    let device = dev_r.unsplit(dev_w);
    tokio::spawn(controller(device));
    let id = tokio::time::timeout(Duration::from_secs(5), table.identify())
        .await
        .expect("a reply")
        .expect("the identity, not the noise");
    assert_eq!(id.to_string(), "ACME,T3,0042,2.1");
}

#[tokio::test]
async fn an_over_long_noise_burst_does_not_swallow_the_next_reply() {
    let (table, read, device) = client_on_line();
    let (dev_r, mut dev_w) = tokio::io::split(device);
    dev_w.write_all(&[b'x'; 300]).await.unwrap();
    dev_w.flush().await.unwrap();
    until_read(&read, 300).await;
    tokio::spawn(controller(dev_r.unsplit(dev_w)));
    let id = tokio::time::timeout(Duration::from_secs(5), table.identify())
        .await
        .expect("a reply")
        .expect("the identity");
    assert_eq!(id.model, "T3");
}
