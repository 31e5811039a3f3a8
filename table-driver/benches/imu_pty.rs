//! Sustained KVH Format A over a real pseudo-terminal pair: frames paced at 5000 Hz (the
//! unit's fastest rate) must all arrive, in order, with nothing rejected or lost; then the
//! unpaced pty throughput. Run with `cargo bench -p table-driver --bench imu_pty`.

use std::time::{Duration, Instant};

use bytes::BytesMut;
use table_driver::imu::reader::spawn_reader;
use table_driver::imu::{FrameEncoder, GyroWords, ImuConfig, ImuFormat, Sample};
use tokio::io::AsyncWriteExt;

fn sample(index: u64) -> Sample {
    Sample {
        index,
        accel_mps2: [0.01, 9.80665, -0.02],
        gyro_radps: [0.0, 1.5, 0.0],
        temperature_c: 40.0,
    }
}

/// Streams `n` frames at `rate_hz` (or as fast as the pty takes them if `None`) and
/// returns (received in order, snapshot, elapsed).
async fn run(
    n: u64,
    rate_hz: Option<f64>,
) -> (u64, table_driver::imu::ImuCountersSnapshot, Duration) {
    let cfg = ImuConfig {
        format: ImuFormat::Kvh1750a,
        rate_hz: rate_hz.unwrap_or(5000.0),
        gyro: GyroWords::Delta,
    };
    let (master, mut slave) = tokio_serial::SerialStream::pair().expect("pty pair");
    let mut reader = spawn_reader(master, cfg, 8192);
    let enc = FrameEncoder::from_config(&cfg);
    let t0 = Instant::now();
    let writer = tokio::spawn(async move {
        // Whole milliseconds' worth of frames per tick, like a UART FIFO draining.
        let per_tick = rate_hz.map_or(500, |r| (r / 1000.0).round() as u64).max(1);
        let mut tick = tokio::time::interval(Duration::from_millis(1));
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Burst);
        let mut next = 0u64;
        let mut buf = BytesMut::new();
        while next < n {
            if rate_hz.is_some() {
                tick.tick().await;
            }
            buf.clear();
            for i in next..(next + per_tick).min(n) {
                enc.encode(&sample(i), &mut buf);
            }
            next = (next + per_tick).min(n);
            slave.write_all(&buf).await.unwrap();
        }
        slave.flush().await.unwrap();
        // Keep the line open until the station has read everything.
        slave
    });
    let mut got = 0u64;
    while got < n {
        match tokio::time::timeout(Duration::from_secs(5), reader.samples.recv()).await {
            Ok(Some(s)) => {
                assert_eq!(s.index, got, "out of order or missing sample");
                got += 1;
            }
            Ok(None) | Err(_) => break,
        }
    }
    let dt = t0.elapsed();
    drop(writer.await.unwrap());
    (got, reader.counters.snapshot(), dt)
}

fn main() {
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let seconds = 20.0;
    let n = (5000.0 * seconds) as u64;
    let (got, c, dt) = rt.block_on(run(n, Some(5000.0)));
    let ok = got == n && c.lost == 0 && c.rejected == 0 && c.discarded_bytes == 0;
    println!(
        "pty KVH at 5000 Hz for {seconds} s: {got}/{n} frames in {:.2} s, lost {}, rejected {}, \
         discarded {} B, consumer_full {}: {}",
        dt.as_secs_f64(),
        c.lost,
        c.rejected,
        c.discarded_bytes,
        c.consumer_full,
        if ok { "PASS (no loss)" } else { "FAIL" }
    );
    let n = 1_000_000;
    let (got, c, dt) = rt.block_on(run(n, None));
    println!(
        "pty KVH unpaced: {got}/{n} frames in {:.2} s = {:.0} frames/s ({:.1} MB/s), lost {}, rejected {}",
        dt.as_secs_f64(),
        got as f64 / dt.as_secs_f64(),
        got as f64 * 36.0 / dt.as_secs_f64() / 1e6,
        c.lost,
        c.rejected
    );
}
