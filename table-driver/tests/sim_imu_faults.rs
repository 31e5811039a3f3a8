//! IMU-side fault injection of the simulator, seen through the station's reader:
//! corrupted frames are rejected (CRC / checksum), dropped frames are counted as lost on
//! the sample clock, a stopped stream delivers nothing until resumed. Also: the same
//! seed gives the same bytes.

use std::time::Duration;

use bytes::BytesMut;
use table_driver::imu::ImuFormat;
use table_driver::imu::reader::spawn_reader;
use table_driver::sim::{SimConfig, Simulator, spawn_in_process};

async fn read_n(
    reader: &mut table_driver::imu::reader::ImuReader,
    n: usize,
) -> Vec<table_driver::imu::Sample> {
    let mut v = Vec::with_capacity(n);
    while v.len() < n {
        let s = tokio::time::timeout(Duration::from_secs(10), reader.samples.recv())
            .await
            .expect("IMU stream stalled")
            .expect("IMU stream closed");
        v.push(s);
    }
    v
}

#[tokio::test]
async fn corrupted_frames_are_rejected_kvh_and_vnimu() {
    for format in [ImuFormat::Kvh1750a, ImuFormat::Vnimu] {
        let sim = spawn_in_process(SimConfig {
            format,
            ..SimConfig::default()
        })
        .unwrap();
        sim.faults.corrupt_imu_frames(0.1);
        let mut reader = spawn_reader(sim.imu_io, sim.imu_config, 1024);
        let mut got = read_n(&mut reader, 5000).await;
        // Clean again, then read on: every corrupted frame has reached the reader.
        sim.faults.corrupt_imu_frames(0.0);
        let corrupted = sim.monitor.counters().frames_corrupted;
        let sent = sim.monitor.counters().frames_sent;
        while got.len() < sent as usize {
            got.extend(read_n(&mut reader, 100).await);
        }
        got.extend(read_n(&mut reader, 200).await);
        let c = reader.counters.snapshot();
        assert!(corrupted > 300, "{format}: {corrupted}");
        let rejected = match format {
            ImuFormat::Kvh1750a => c.rejected_by_reason.crc,
            ImuFormat::Vnimu => c.rejected_by_reason.checksum,
        };
        // Every corrupted frame is rejected for its check, nothing else is.
        assert_eq!(rejected, corrupted, "{format}: {c:?}");
        assert_eq!(c.rejected, rejected, "{format}: {c:?}");
        if format == ImuFormat::Kvh1750a {
            // The gaps the rejected frames leave are on the sample clock.
            assert_eq!(c.lost, corrupted, "{c:?}");
            assert_eq!(got.last().unwrap().index + 1, got.len() as u64 + c.lost);
        }
    }
}

#[tokio::test]
async fn dropped_frames_are_lost_samples_on_the_clock() {
    let sim = spawn_in_process(SimConfig::default()).unwrap();
    let mut reader = spawn_reader(sim.imu_io, sim.imu_config, 1024);
    let a = read_n(&mut reader, 100).await;
    sim.faults.drop_next_imu_frames(7);
    let b = read_n(&mut reader, 2000).await;
    let c = reader.counters.snapshot();
    assert_eq!(c.lost, 7);
    assert_eq!(c.rejected, 0);
    let all: Vec<u64> = a.iter().chain(&b).map(|s| s.index).collect();
    let gaps: Vec<u64> = all
        .windows(2)
        .map(|w| w[1] - w[0] - 1)
        .filter(|g| *g > 0)
        .collect();
    assert_eq!(gaps, [7]);
    assert_eq!(sim.monitor.counters().frames_dropped, 7);

    // A random fraction: still exactly accounted for.
    sim.faults.drop_imu_frames(0.05);
    let d = read_n(&mut reader, 5000).await;
    let c = reader.counters.snapshot();
    assert_eq!(
        d.last().unwrap().index + 1,
        (a.len() + b.len() + d.len()) as u64 + c.lost
    );
    assert!(c.lost > 150, "{c:?}");
}

#[tokio::test]
async fn stopped_imu_sends_nothing_until_resumed() {
    let sim = spawn_in_process(SimConfig::default()).unwrap();
    let mut reader = spawn_reader(sim.imu_io, sim.imu_config, 1024);
    let before = read_n(&mut reader, 200).await;
    sim.faults.stop_imu(true);
    // Frames already in flight drain, then nothing.
    let quiet = async {
        loop {
            match tokio::time::timeout(Duration::from_millis(300), reader.samples.recv()).await {
                Err(_) => break true,
                Ok(None) => break false,
                Ok(Some(_)) => {}
            }
        }
    };
    let sent_before = sim.monitor.counters();
    assert!(quiet.await, "stream kept going or closed");
    assert!(!reader.counters.snapshot().disconnected);
    // The world ran on in real time meanwhile: the clock advanced without frames.
    let sent_after = sim.monitor.counters();
    assert_eq!(sent_after.frames_sent, sent_before.frames_sent);
    assert!(
        sent_after.next_index >= sent_before.next_index + 250,
        "{sent_after:?}"
    );
    sim.faults.stop_imu(false);
    let after = read_n(&mut reader, 10).await;
    // KVH sees the silence as a sequence gap (modulo 128, the format's limit; a station
    // notices a long silence by its own wall-clock timeout).
    let c = reader.counters.snapshot();
    assert!(c.lost > 0, "{c:?}");
    assert_eq!(after[0].index, before.last().unwrap().index + 1 + c.lost);
}

#[test]
fn same_seed_same_bytes() {
    let bytes = |seed: u64| {
        let sim = Simulator::new(SimConfig {
            seed,
            ..SimConfig::default()
        })
        .unwrap();
        for line in ["MOVEABS 2 30", "MODE 1 RATE", "RATE 1 45"] {
            sim.command(line);
        }
        let (mut imu, _server) = sim.into_parts();
        let mut buf = BytesMut::new();
        imu.generate(20_000, &mut buf);
        buf
    };
    let a = bytes(3);
    assert_eq!(a.len(), 20_000 * 36);
    assert_eq!(a, bytes(3));
    assert_ne!(a, bytes(4));
}
