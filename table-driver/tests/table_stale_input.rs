//! Line noise that reached the station before a command (a fragment without its
//! terminator, an over-long burst, stray complete lines) is discarded before the command
//! is sent, so the command's reply is read clean.

use std::time::Duration;

use table_driver::table;
use tokio::io::{AsyncBufReadExt, AsyncWriteExt, BufReader, DuplexStream};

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
    let (station, device) = tokio::io::duplex(4096);
    let (table, _task) = table::spawn(station);
    let (dev_r, mut dev_w) = tokio::io::split(device);
    // Noise while the line is idle: a stray line, then a fragment without terminator.
    dev_w
        .write_all(b"~~\x1b[0mnoise\n#~ @@ garbage")
        .await
        .unwrap();
    dev_w.flush().await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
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
    let (station, device) = tokio::io::duplex(4096);
    let (table, _task) = table::spawn(station);
    let (dev_r, mut dev_w) = tokio::io::split(device);
    dev_w.write_all(&[b'x'; 300]).await.unwrap();
    dev_w.flush().await.unwrap();
    tokio::time::sleep(Duration::from_millis(200)).await;
    tokio::spawn(controller(dev_r.unsplit(dev_w)));
    let id = tokio::time::timeout(Duration::from_secs(5), table.identify())
        .await
        .expect("a reply")
        .expect("the identity");
    assert_eq!(id.model, "T3");
}
