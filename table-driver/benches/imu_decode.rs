//! IMU throughput figures: KVH Format A decode (target ≥ 2 M frames/s per core), `$VNIMU`
//! decode, frame encoding, the reader task end to end, and simulated-IMU sample generation.
//! Run with `cargo bench -p table-driver --bench imu_decode`; prints one line per figure.

use std::hint::black_box;
use std::time::{Duration, Instant};

use bytes::BytesMut;
use table_driver::imu::kvh::KvhDecoder;
use table_driver::imu::reader::spawn_reader;
use table_driver::imu::vnimu::VnimuDecoder;
use table_driver::imu::{FrameEncoder, GyroWords, ImuConfig, ImuEvent, ImuFormat, Sample};
use table_driver::sim::imu_model::{ImuModel, ImuSimConfig};
use table_driver::sim::kinematics::{BaseAttitude, GimbalState, platter_motion};
use tokio::io::AsyncWriteExt;
use tokio_util::codec::Decoder;

const RATE_HZ: f64 = 1000.0;

/// Best of `reps` runs of `f`, which processes `n` items; returns items per second.
fn best_rate(reps: usize, n: u64, mut f: impl FnMut() -> u64) -> f64 {
    let mut best = Duration::MAX;
    for _ in 0..reps {
        let t = Instant::now();
        let done = f();
        let dt = t.elapsed();
        assert_eq!(done, n, "benchmark processed a wrong number of items");
        best = best.min(dt);
    }
    n as f64 / best.as_secs_f64()
}

fn samples(n: u64) -> Vec<Sample> {
    let cfg = ImuSimConfig::default();
    let mut m = ImuModel::new(&cfg, 1);
    let base = BaseAttitude::default();
    (0..n)
        .map(|i| {
            let t = i as f64 / RATE_HZ;
            let g = GimbalState {
                angle_rad: [1.5 * t, 0.7, 0.3],
                rate_rads: [1.5, 0.0, 0.0],
                accel_rads2: [0.0; 3],
            };
            m.sample(&platter_motion(&g, &base), i, RATE_HZ)
        })
        .collect()
}

fn encoded(format: ImuFormat, s: &[Sample]) -> BytesMut {
    let enc = FrameEncoder::new(format, GyroWords::Delta, RATE_HZ);
    let mut b = BytesMut::new();
    for x in s {
        enc.encode(x, &mut b);
    }
    b
}

fn decode_count<D: Decoder<Item = ImuEvent, Error = std::io::Error>>(
    mut d: D,
    wire: &BytesMut,
) -> u64 {
    let mut b = wire.clone();
    let mut n = 0;
    let mut acc = 0.0;
    while let Some(ev) = d.decode(&mut b).unwrap() {
        if let ImuEvent::Sample { sample, .. } = ev {
            acc += sample.accel_mps2[0];
            n += 1;
        }
    }
    black_box(acc);
    n
}

fn main() {
    let n_kvh = 2_000_000u64;
    let n_vn = 300_000u64;
    let s = samples(n_kvh);
    let kvh = encoded(ImuFormat::Kvh1750a, &s);
    let vn = encoded(ImuFormat::Vnimu, &s[..n_vn as usize]);
    println!(
        "imu_decode: {} KVH frames ({} MB), {} $VNIMU lines ({:.1} MB)",
        n_kvh,
        kvh.len() / 1_000_000,
        n_vn,
        vn.len() as f64 / 1e6
    );

    let r = best_rate(5, n_kvh, || {
        decode_count(KvhDecoder::new(GyroWords::Delta, RATE_HZ), &kvh)
    });
    println!(
        "kvh1750a decode:          {:>8.2} M frames/s  (target >= 2 M/s: {})  {:.0} MB/s",
        r / 1e6,
        if r >= 2e6 { "PASS" } else { "FAIL" },
        r * 36.0 / 1e6
    );

    let r = best_rate(5, n_vn, || decode_count(VnimuDecoder::new(), &vn));
    println!(
        "vnimu decode:             {:>8.2} M lines/s   ({:.0} MB/s)",
        r / 1e6,
        r * (vn.len() as f64 / n_vn as f64) / 1e6
    );

    let enc = FrameEncoder::new(ImuFormat::Kvh1750a, GyroWords::Delta, RATE_HZ);
    let r = best_rate(3, n_kvh, || {
        let mut b = BytesMut::with_capacity(36 * n_kvh as usize);
        for x in &s {
            enc.encode(x, &mut b);
        }
        black_box(&b);
        (b.len() / 36) as u64
    });
    println!("kvh1750a encode:          {:>8.2} M frames/s", r / 1e6);

    let enc = FrameEncoder::new(ImuFormat::Vnimu, GyroWords::Delta, RATE_HZ);
    let r = best_rate(3, n_vn, || {
        let mut b = BytesMut::new();
        for x in &s[..n_vn as usize] {
            enc.encode(x, &mut b);
        }
        black_box(&b);
        b.iter().filter(|&&c| c == b'\n').count() as u64
    });
    println!("vnimu encode:             {:>8.2} M lines/s", r / 1e6);

    // The reader task end to end: duplex → FramedRead → decoder → counters → mpsc.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let n_reader = 1_000_000u64;
    let wire = kvh.clone().freeze().slice(..(36 * n_reader) as usize);
    let r = best_rate(3, n_reader, || {
        rt.block_on(async {
            let (mut dev, station) = tokio::io::duplex(1 << 16);
            let cfg = ImuConfig {
                format: ImuFormat::Kvh1750a,
                rate_hz: RATE_HZ,
                gyro: GyroWords::Delta,
            };
            let mut reader = spawn_reader(station, cfg, 4096);
            let bytes = wire.clone();
            let w = tokio::spawn(async move { dev.write_all(&bytes).await.unwrap() });
            let mut n = 0u64;
            while let Some(x) = reader.samples.recv().await {
                black_box(x);
                n += 1;
            }
            w.await.unwrap();
            n
        })
    });
    println!(
        "reader task (duplex, 1 thread): {:>6.2} M samples/s ({:.0}x a 5000 Hz unit)",
        r / 1e6,
        r / 5000.0
    );

    // Simulated IMU: the sensor model alone, and with the platter kinematics per sample.
    let n_model = 2_000_000u64;
    let cfg = ImuSimConfig::default();
    let base = BaseAttitude::default();
    let g = GimbalState {
        angle_rad: [0.3, 0.7, 0.3],
        rate_rads: [1.5, 0.0, 0.0],
        accel_rads2: [0.0; 3],
    };
    let motion = platter_motion(&g, &base);
    let r = best_rate(3, n_model, || {
        let mut m = ImuModel::new(&cfg, 2);
        let mut acc = 0.0;
        for i in 0..n_model {
            acc += m.sample(black_box(&motion), i, RATE_HZ).accel_mps2[1];
        }
        black_box(acc);
        n_model
    });
    println!(
        "ImuModel::sample:         {:>8.2} M samples/s ({:.0}x real time at 1000 Hz)",
        r / 1e6,
        r / RATE_HZ
    );
    let r = best_rate(3, n_model, || {
        let mut m = ImuModel::new(&cfg, 2);
        let mut acc = 0.0;
        for i in 0..n_model {
            let t = i as f64 / RATE_HZ;
            let g = GimbalState {
                angle_rad: [1.5 * t, 0.7, 0.3],
                ..g
            };
            acc += m.sample(&platter_motion(&g, &base), i, RATE_HZ).accel_mps2[1];
        }
        black_box(acc);
        n_model
    });
    println!(
        "platter_motion + sample:  {:>8.2} M samples/s ({:.0}x real time at 1000 Hz)",
        r / 1e6,
        r / RATE_HZ
    );
}
