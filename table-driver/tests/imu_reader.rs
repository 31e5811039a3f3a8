//! The IMU reader task over in-process duplex streams and a real pty pair.

use std::io;
use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::Duration;

use bytes::BytesMut;
use table_driver::imu::reader::{ReaderEnd, is_disconnect_error, spawn_reader};
use table_driver::imu::{FrameEncoder, GyroWords, ImuConfig, ImuFormat, Sample};
use tokio::io::{AsyncRead, AsyncWriteExt, ReadBuf};

fn sample(index: u64) -> Sample {
    Sample {
        index,
        accel_mps2: [0.001 * index as f64, 9.80665, -0.5],
        gyro_radps: [0.0, 1.2345678, 0.0],
        temperature_c: 40.0,
    }
}

fn stream(cfg: &ImuConfig, indexes: impl IntoIterator<Item = u64>) -> BytesMut {
    let enc = FrameEncoder::from_config(cfg);
    let mut b = BytesMut::new();
    for i in indexes {
        enc.encode(&sample(i), &mut b);
    }
    b
}

const KVH: ImuConfig = ImuConfig {
    format: ImuFormat::Kvh1750a,
    rate_hz: 1000.0,
    gyro: GyroWords::Delta,
};

#[tokio::test]
async fn eof_closes_channel_and_marks_disconnected() {
    for cfg in [
        KVH,
        ImuConfig {
            format: ImuFormat::Vnimu,
            rate_hz: 200.0,
            gyro: GyroWords::Rate,
        },
    ] {
        let (mut dev, station) = tokio::io::duplex(4096);
        let mut r = spawn_reader(station, cfg, 64);
        let bytes = stream(&cfg, 0..100);
        let writer = tokio::spawn(async move {
            dev.write_all(&bytes).await.unwrap();
            // Dropping `dev` is EOF for the station side.
        });
        let mut got = vec![];
        while let Some(s) = r.samples.recv().await {
            got.push(s);
        }
        writer.await.unwrap();
        assert_eq!(got.len(), 100, "{}", cfg.format);
        assert!(got.iter().enumerate().all(|(i, s)| s.index == i as u64));
        assert!((got[42].accel_mps2[0] - 0.042).abs() < 1e-6);
        assert!((got[42].gyro_radps[1] - 1.2345678).abs() < 1e-6);
        let c = r.counters.snapshot();
        assert!(c.disconnected);
        assert_eq!((c.frames, c.rejected, c.lost), (100, 0, 0));
        assert!(matches!(r.task.await.unwrap(), ReaderEnd::Eof));
        assert_eq!(r.last_sample.borrow().unwrap().index, 99);
    }
}

#[tokio::test]
async fn counters_track_rejections_and_gaps_through_the_reader() {
    let (mut dev, station) = tokio::io::duplex(1 << 16);
    let mut r = spawn_reader(station, KVH, 1024);
    let mut b = stream(&KVH, 0..10);
    b.extend_from_slice(b"\x00\x01garbage");
    let mut bad = stream(&KVH, [10]);
    bad[5] ^= 0xFF;
    b.extend_from_slice(&bad);
    b.extend_from_slice(&stream(&KVH, 11..20));
    b.extend_from_slice(&stream(&KVH, 25..30)); // the simulator dropped 20..25
    dev.write_all(&b).await.unwrap();
    drop(dev);
    let mut idx = vec![];
    while let Some(s) = r.samples.recv().await {
        idx.push(s.index);
    }
    let want: Vec<u64> = (0..10).chain(11..20).chain(25..30).collect();
    assert_eq!(idx, want);
    let c = r.counters.snapshot();
    assert_eq!(c.frames, 24);
    assert_eq!(c.rejected_by_reason.crc, 1);
    assert_eq!(c.rejected, 1);
    assert_eq!(c.lost, 6);
    assert_eq!(c.discarded_bytes, 9 + 32);
    assert!(c.disconnected);
}

#[tokio::test]
async fn slow_consumer_is_counted_and_loses_nothing() {
    let (mut dev, station) = tokio::io::duplex(1 << 20);
    let mut r = spawn_reader(station, KVH, 4);
    let n = 2000u64;
    dev.write_all(&stream(&KVH, 0..n)).await.unwrap();
    drop(dev);
    let mut next = 0u64;
    while let Some(s) = r.samples.recv().await {
        assert_eq!(s.index, next, "a sample went missing");
        next += 1;
        if next.is_multiple_of(100) {
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }
    assert_eq!(next, n);
    let c = r.counters.snapshot();
    assert_eq!(c.frames, n);
    assert!(c.consumer_full > 0, "{c:?}");
    assert_eq!(c.lost, 0);
}

#[tokio::test]
async fn stalled_imu_is_visible_to_a_consumer_timeout() {
    let (mut dev, station) = tokio::io::duplex(4096);
    let mut r = spawn_reader(station, KVH, 64);
    dev.write_all(&stream(&KVH, 0..5)).await.unwrap();
    for _ in 0..5 {
        r.samples.recv().await.unwrap();
    }
    let before = r.last_sample.borrow().unwrap();
    assert_eq!(before.index, 4);
    // The line stays open but silent: the consumer's own timeout fires, nothing is
    // disconnected, and the last-sample stamp stops moving.
    let t = tokio::time::timeout(Duration::from_millis(150), r.samples.recv()).await;
    assert!(t.is_err(), "no sample should arrive");
    assert!(!r.counters.snapshot().disconnected);
    assert_eq!(*r.last_sample.borrow(), Some(before));
    assert!(before.at.elapsed() >= Duration::from_millis(150));
    // Streaming resumes.
    dev.write_all(&stream(&KVH, 5..6)).await.unwrap();
    assert_eq!(r.samples.recv().await.unwrap().index, 5);
}

/// Yields some bytes, then fails like a closed pty on Linux.
struct EioAfter(Option<BytesMut>);

impl AsyncRead for EioAfter {
    fn poll_read(
        mut self: Pin<&mut Self>,
        _cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        match self.0.take() {
            Some(b) => {
                buf.put_slice(&b);
                Poll::Ready(Ok(()))
            }
            None => Poll::Ready(Err(io::Error::from_raw_os_error(nix::libc::EIO))),
        }
    }
}

#[tokio::test]
async fn eio_is_a_disconnect() {
    let mut r = spawn_reader(EioAfter(Some(stream(&KVH, 0..3))), KVH, 16);
    let mut n = 0;
    while r.samples.recv().await.is_some() {
        n += 1;
    }
    assert_eq!(n, 3);
    assert!(r.counters.snapshot().disconnected);
    match r.task.await.unwrap() {
        ReaderEnd::Disconnected(e) => assert!(is_disconnect_error(&e), "{e}"),
        other => panic!("{other:?}"),
    }
}

#[tokio::test]
async fn closed_pty_reads_as_disconnect() {
    let (master, mut slave) = tokio_serial::SerialStream::pair().expect("pty pair");
    let mut r = spawn_reader(master, KVH, 64);
    slave.write_all(&stream(&KVH, 0..50)).await.unwrap();
    slave.flush().await.unwrap();
    let mut n = 0u64;
    while n < 50 {
        let s = tokio::time::timeout(Duration::from_secs(5), r.samples.recv())
            .await
            .expect("samples over the pty")
            .expect("open");
        assert_eq!(s.index, n);
        n += 1;
    }
    drop(slave);
    let end = tokio::time::timeout(Duration::from_secs(5), r.samples.recv())
        .await
        .expect("a closed pty must not hang the reader");
    assert!(end.is_none());
    assert!(r.counters.snapshot().disconnected);
    match r.task.await.unwrap() {
        ReaderEnd::Disconnected(e) => assert!(is_disconnect_error(&e), "{e}"),
        other => panic!("a closed pty reads as EIO, got {other:?}"),
    }
}

#[tokio::test]
async fn dropped_receiver_stops_the_reader() {
    let (mut dev, station) = tokio::io::duplex(1 << 16);
    let r = spawn_reader(station, KVH, 2);
    let task = r.task;
    drop(r.samples);
    dev.write_all(&stream(&KVH, 0..10)).await.unwrap();
    assert!(matches!(
        tokio::time::timeout(Duration::from_secs(5), task)
            .await
            .unwrap()
            .unwrap(),
        ReaderEnd::ConsumerClosed
    ));
    assert!(!r.counters.snapshot().disconnected);
}
