//! KVH Format A and `$VNIMU` decoders: the spec's examples, resync, the sample clock.

use bytes::BytesMut;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use table_driver::imu::kvh::{self, KvhDecoder, KvhFrame};
use table_driver::imu::vnimu::{self, VnimuDecoder};
use table_driver::imu::{
    FrameEncoder, GyroWords, ImuCounters, ImuDecoder, ImuEvent, ImuFormat, RejectReason, Sample,
};
use tokio_util::codec::Decoder;

const G: f64 = 9.80665;

fn hex(s: &str) -> Vec<u8> {
    let s: String = s.split_whitespace().collect();
    (0..s.len() / 2)
        .map(|i| u8::from_str_radix(&s[2 * i..2 * i + 2], 16).unwrap())
        .collect()
}

fn golden() -> [u8; 36] {
    hex("FE81FF55 37A96A6E 38586C1F B75BF862 BF803E78 BB650D28 3B0A37AC 77 3D 0028 4BFA34D8")
        .try_into()
        .unwrap()
}

/// Runs a decoder over the bytes (then EOF), collecting every event.
fn events<D: Decoder<Item = ImuEvent, Error = std::io::Error>>(
    d: &mut D,
    bytes: &[u8],
) -> Vec<ImuEvent> {
    let mut b = BytesMut::from(bytes);
    let mut out = vec![];
    while let Some(ev) = d.decode(&mut b).unwrap() {
        out.push(ev);
    }
    while let Some(ev) = d.decode_eof(&mut b).unwrap() {
        out.push(ev);
    }
    assert!(b.is_empty());
    out
}

fn samples(evs: &[ImuEvent]) -> Vec<(Sample, u64)> {
    evs.iter()
        .filter_map(|e| match e {
            ImuEvent::Sample { sample, lost } => Some((*sample, *lost)),
            _ => None,
        })
        .collect()
}

fn count(evs: &[ImuEvent]) -> table_driver::imu::ImuCountersSnapshot {
    let c = ImuCounters::new();
    evs.iter().for_each(|e| c.record(e));
    c.snapshot()
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}

#[test]
fn kvh_golden_frame_decodes_and_reencodes_byte_exact() {
    let g = golden();
    let f = KvhFrame::parse(&g).unwrap();
    let want_gyro = [2.0196e-5, 5.1599e-5, -1.3111e-5];
    let want_acc = [-1.00191, -0.00350, 0.00211];
    for k in 0..3 {
        assert!(
            rel(f64::from(f.gyro[k]), want_gyro[k]) < 1e-4,
            "gyro {k}: {}",
            f.gyro[k]
        );
        assert!(
            rel(f64::from(f.accel_g[k]), want_acc[k]) < 2e-3,
            "accel {k}: {}",
            f.accel_g[k]
        );
    }
    assert_eq!(f.status, 0x77);
    assert_eq!(f.seq, 61);
    assert_eq!(f.temperature_c, 40);
    assert_eq!(
        u32::from_be_bytes(g[32..36].try_into().unwrap()),
        0x4BFA34D8
    );
    assert_eq!(f.to_bytes(), g);

    // Through the decoder, as rate words: SI units.
    let ev = events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &g);
    let [(s, 0)] = samples(&ev)[..] else {
        panic!("{ev:?}")
    };
    assert_eq!(s.index, 0);
    assert!(rel(s.accel_mps2[0], -1.00191 * G) < 1e-5);
    assert_eq!(s.accel_mps2[2], f64::from(f.accel_g[2]) * G);
    assert_eq!(s.gyro_radps[1], f64::from(f.gyro[1]));
    assert_eq!(s.temperature_c, 40.0);
    // …and back to the same 36 bytes.
    assert_eq!(kvh::encode_frame(&s, 61, GyroWords::Rate, 1000.0), g);

    // As delta-angle words at 1000 Hz: rad per sample ÷ 1 ms.
    let ev = events(&mut KvhDecoder::new(GyroWords::Delta, 1000.0), &g);
    let [(d, 0)] = samples(&ev)[..] else { panic!() };
    for k in 0..3 {
        assert!(rel(d.gyro_radps[k], f64::from(f.gyro[k]) * 1000.0) < 1e-15);
    }
    assert_eq!(kvh::encode_frame(&d, 61, GyroWords::Delta, 1000.0), g);
}

#[test]
fn gyro_delta_vs_rate_conversion() {
    let s = Sample {
        index: 5,
        accel_mps2: [0.1, -9.8, 0.3],
        gyro_radps: [1.5, -0.25, 0.001],
        temperature_c: 31.4,
    };
    for rate_hz in [100.0, 1000.0, 5000.0] {
        let delta = KvhFrame::parse(&kvh::encode_frame(&s, 5, GyroWords::Delta, rate_hz)).unwrap();
        let rate = KvhFrame::parse(&kvh::encode_frame(&s, 5, GyroWords::Rate, rate_hz)).unwrap();
        for k in 0..3 {
            // On the wire: rad per sample vs rad/s.
            assert_eq!(delta.gyro[k], (s.gyro_radps[k] / rate_hz) as f32);
            assert_eq!(rate.gyro[k], s.gyro_radps[k] as f32);
        }
        assert_eq!(delta.temperature_c, 31);
        for (gw, bytes) in [
            (
                GyroWords::Delta,
                kvh::encode_frame(&s, 5, GyroWords::Delta, rate_hz),
            ),
            (
                GyroWords::Rate,
                kvh::encode_frame(&s, 5, GyroWords::Rate, rate_hz),
            ),
        ] {
            let [(r, _)] = samples(&events(&mut KvhDecoder::new(gw, rate_hz), &bytes))[..] else {
                panic!()
            };
            for k in 0..3 {
                assert!(
                    rel(r.gyro_radps[k], s.gyro_radps[k]) < 1.2e-7,
                    "{gw} {rate_hz}"
                );
            }
        }
    }
    // Reading delta words as rates is off by the rate: the setting matters.
    let b = kvh::encode_frame(&s, 0, GyroWords::Delta, 1000.0);
    let [(wrong, _)] = samples(&events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &b))[..]
    else {
        panic!()
    };
    assert!(rel(wrong.gyro_radps[0] * 1000.0, 1.5) < 1e-6);
}

fn frame(seq: u8, ax: f64) -> [u8; 36] {
    kvh::encode_frame(
        &Sample {
            index: 0,
            accel_mps2: [ax, 0.0, -G],
            gyro_radps: [0.0; 3],
            temperature_c: 25.0,
        },
        seq,
        GyroWords::Rate,
        1000.0,
    )
}

#[test]
fn kvh_resync_after_garbage_partial_frame_and_bad_crc() {
    let mut rng = StdRng::seed_from_u64(9);
    let mut bytes = vec![];
    // Random garbage without 0xFE (so it cannot contain a header), then frame seq 0.
    let garbage: Vec<u8> = (0..53).map(|_| rng.random_range(0..0xFEu8)).collect();
    bytes.extend(&garbage);
    bytes.extend(frame(0, 1.0));
    // A partial frame (header + 20 bytes), then seq 1.
    bytes.extend(&frame(99, 9.0)[..24]);
    bytes.extend(frame(1, 2.0));
    // A corrupted CRC (seq 2), then seq 3.
    let mut bad = frame(2, 3.0);
    bad[20] ^= 0x01;
    bytes.extend(bad);
    bytes.extend(frame(3, 4.0));
    // Fully random bytes (may hold 0xFE), then seq 4 and 5.
    let noise: Vec<u8> = (0..200).map(|_| rng.random()).collect();
    bytes.extend(&noise);
    bytes.extend(frame(4, 5.0));
    bytes.extend(frame(5, 6.0));

    let evs = events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &bytes);
    let got: Vec<(u64, f64, u64)> = samples(&evs)
        .iter()
        .map(|(s, l)| (s.index, s.accel_mps2[0], *l))
        .collect();
    // seq 2 lost to its bad CRC: a gap of one.
    assert_eq!(
        got.iter().map(|g| (g.0, g.2)).collect::<Vec<_>>(),
        vec![(0, 0), (1, 0), (3, 1), (4, 0), (5, 0)]
    );
    for (g, want) in got.iter().zip([1.0, 2.0, 4.0, 5.0, 6.0]) {
        assert!((g.1 - want).abs() < 1e-6);
    }
    let c = count(&evs);
    assert_eq!(c.frames, 5);
    // The truncated frame fails its CRC (its 36 bytes run into the next frame), as does
    // the corrupted one; the random block may add at most a few false header hits.
    assert!(c.rejected_by_reason.crc >= 2, "{c:?}");
    assert_eq!(c.rejected, c.rejected_by_reason.crc);
    assert_eq!(c.lost, 1);
    assert!(c.discarded_bytes >= 53 + 20 + 200 - 8, "{c:?}");
}

#[test]
fn kvh_truncated_frame_at_end_of_stream_is_discarded() {
    let mut b = frame(0, 1.0).to_vec();
    b.extend(&frame(1, 1.0)[..30]);
    let evs = events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &b);
    assert_eq!(samples(&evs).len(), 1);
    assert_eq!(count(&evs).discarded_bytes, 30);
}

#[test]
fn kvh_sequence_wrap_is_not_a_gap_and_gaps_advance_the_clock() {
    let mut b = vec![];
    for seq in [125u8, 126, 127, 0, 1, 4, 5, 127, 0] {
        b.extend(frame(seq, 0.0));
    }
    let evs = events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &b);
    let got: Vec<(u64, u64)> = samples(&evs).iter().map(|(s, l)| (s.index, *l)).collect();
    // 125..=1 continuous across the wrap; 1→4 loses 2; 5→127 loses 121.
    assert_eq!(
        got,
        vec![
            (0, 0),
            (1, 0),
            (2, 0),
            (3, 0),
            (4, 0),
            (7, 2),
            (8, 0),
            (130, 121),
            (131, 0)
        ]
    );
    assert_eq!(count(&evs).lost, 123);
}

#[test]
fn kvh_encoder_sequence_follows_index_so_drops_show_as_gaps() {
    let enc = FrameEncoder::new(ImuFormat::Kvh1750a, GyroWords::Delta, 1000.0);
    let mut b = BytesMut::new();
    // The simulator drops indexes 3, 4 and 200.
    for index in (0..300u64).filter(|i| ![3, 4, 200].contains(i)) {
        let s = Sample {
            index,
            accel_mps2: [0.0, G, 0.0],
            gyro_radps: [0.0, 1.5, 0.0],
            temperature_c: 40.0,
        };
        enc.encode(&s, &mut b);
    }
    let evs = events(&mut KvhDecoder::new(GyroWords::Delta, 1000.0), &b);
    let s = samples(&evs);
    assert_eq!(s.len(), 297);
    assert!(s.iter().all(|(x, _)| ![3, 4, 200].contains(&x.index)));
    assert_eq!(s.last().unwrap().0.index, 299);
    assert_eq!(count(&evs).lost, 3);
}

#[test]
fn kvh_other_headers_are_skipped_not_errors() {
    let mut b = vec![];
    b.extend(frame(10, 1.0));
    // Format B, Format C and BIT messages with bodies of their own.
    b.extend(hex(
        "FE81FF56 0102030405060708090A0B0C0D0E0F101112131415161718191A1B1C1D1E1F20",
    ));
    b.extend(frame(11, 2.0));
    b.extend(hex("FE81FF57 AABBCCDD"));
    b.extend(hex("FE8100AA 00 11 22 33 44 55 66"));
    b.extend(frame(12, 3.0));
    let evs = events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &b);
    let c = count(&evs);
    assert_eq!(c.frames, 3);
    assert_eq!(c.skipped_headers, 3);
    assert_eq!(c.rejected, 0);
    assert_eq!(c.lost, 0);
    assert_eq!(
        c.discarded_bytes, 0,
        "bodies of skipped messages are not garbage"
    );
    assert_eq!(
        samples(&evs)
            .iter()
            .map(|(s, _)| s.index)
            .collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
}

#[test]
fn kvh_invalid_status_is_rejected_but_keeps_the_clock() {
    let mut b = vec![];
    b.extend(frame(0, 1.0));
    let mut f = KvhFrame::parse(&frame(1, 1.0)).unwrap();
    f.status = 0x67; // accel X invalid
    b.extend(f.to_bytes());
    f.status = 0x76; // gyro X invalid
    f.seq = 2;
    b.extend(f.to_bytes());
    b.extend(frame(3, 1.0));
    let evs = events(&mut KvhDecoder::new(GyroWords::Rate, 1000.0), &b);
    let c = count(&evs);
    assert_eq!(c.frames, 2);
    assert_eq!(c.rejected_by_reason.invalid, 2);
    assert_eq!(c.lost, 0);
    assert_eq!(
        samples(&evs)
            .iter()
            .map(|(s, _)| s.index)
            .collect::<Vec<_>>(),
        vec![0, 3]
    );
    let detail = evs
        .iter()
        .find_map(|e| match e {
            ImuEvent::Rejected {
                reason: RejectReason::Invalid,
                detail,
                ..
            } => Some(detail.clone()),
            _ => None,
        })
        .unwrap();
    assert!(detail.contains("0x67"), "{detail}");
}

#[test]
fn kvh_decoder_handles_byte_by_byte_delivery() {
    let mut all = vec![];
    for seq in 0..5u8 {
        all.extend(frame(seq, f64::from(seq)));
    }
    let mut d = KvhDecoder::new(GyroWords::Rate, 1000.0);
    let mut b = BytesMut::new();
    let mut got = vec![];
    for byte in all {
        b.extend_from_slice(&[byte]);
        while let Some(ev) = d.decode(&mut b).unwrap() {
            got.push(ev);
        }
    }
    assert_eq!(samples(&got).len(), 5);
    assert_eq!(got.len(), 5, "no spurious events: {got:?}");
}

// ---- $VNIMU ----

const VNYMR: &str = "$VNYMR,-078.104,+005.642,+023.096,+00.0125,+00.1252,-00.1042,+00.878,-03.762,-08.854,-00.010387,-00.028062,-00.061305*68";

fn vn_line(body: &str) -> String {
    format!("${body}*{:02X}\r\n", vnimu::checksum(body.as_bytes()))
}

#[test]
fn vectornav_checksum_example_from_the_manual() {
    let body = &VNYMR[1..VNYMR.find('*').unwrap()];
    assert_eq!(vnimu::checksum(body.as_bytes()), 0x68);
    assert_eq!(vn_line(body), format!("{VNYMR}\r\n"));
    // Same line with a wrong checksum is rejected as `checksum`; as given it is skipped.
    let evs = events(
        &mut VnimuDecoder::new(),
        format!("{VNYMR}\r\n{}\r\n", VNYMR.replace("*68", "*69")).as_bytes(),
    );
    let c = count(&evs);
    assert_eq!(c.skipped_headers, 1);
    assert_eq!(c.rejected_by_reason.checksum, 1);
}

#[test]
fn vnimu_decodes_fields_in_si_and_any_case_checksum() {
    let body = "VNIMU,+0.2178,-0.0343,+0.5472,-00.032,+00.056,-09.803,-0.001136,+0.000427,-0.000101,+25.8,+085.612";
    let upper = vn_line(body);
    // Lowercase checksum digits are accepted ("5d").
    let lower = "$VNIMU,0,0,0,1,2,3,4,5,6,7,8*5d\r\n";
    // Bare LF, no sign, exponent notation.
    let body2 = "VNIMU,0,0,0,1e-3,-2.5E+0,9.8,.5,-0.,3,20,100";
    let lf = vn_line(body2).replace("\r\n", "\n");
    let text = format!("{upper}{lower}{lf}");
    let evs = events(&mut VnimuDecoder::new(), text.as_bytes());
    let s = samples(&evs);
    assert_eq!(s.len(), 3, "{evs:?}");
    assert_eq!(s[0].0.accel_mps2, [-0.032, 0.056, -9.803]);
    assert_eq!(s[0].0.gyro_radps, [-0.001136, 0.000427, -0.000101]);
    assert_eq!(s[0].0.temperature_c, 25.8);
    assert_eq!(s[1].0.accel_mps2, [1.0, 2.0, 3.0]);
    assert_eq!(s[2].0.accel_mps2, [1e-3, -2.5, 9.8]);
    assert_eq!(s[2].0.gyro_radps, [0.5, 0.0, 3.0]);
    assert_eq!(
        s.iter().map(|x| x.0.index).collect::<Vec<_>>(),
        vec![0, 1, 2]
    );
}

#[test]
fn vnimu_rejections_errors_and_skips() {
    let ok = vn_line("VNIMU,0,0,0,1,2,3,4,5,6,7,8");
    let mut bad_cs = ok.clone();
    bad_cs.replace_range(bad_cs.len() - 4..bad_cs.len() - 2, "00");
    let text = [
        "garbage before\r\n".to_string(),
        ok.clone(),
        bad_cs,                                            // checksum
        vn_line("VNIMU,0,0,0,1,2,3,4,5,6,7"),              // parse: 10 numbers
        vn_line("VNIMU,0,0,0,1,2,x,4,5,6,7,8"),            // parse: not a number
        vn_line("VNIMU,0,0,0,1,2,NaN,4,5,6,7,8"),          // parse: not finite
        "$VNIMU,0,0,0,1,2,3,4,5,6,7,8\r\n".to_string(),    // parse: no checksum
        "$VNIMU,0,0,0,1,2,3,4,5,6,7,8*ZZ\r\n".to_string(), // parse: not hex
        "$VNIMU,0,0,0,1,2,3,4".to_string(),                // parse: cut by the next '$'
        vn_line("VNERR,03"),                               // device error
        vn_line("VNQMR,1,2,3,4"),                          // skipped
        ok.clone(),
    ]
    .concat();
    let evs = events(&mut VnimuDecoder::new(), text.as_bytes());
    let c = count(&evs);
    assert_eq!(c.frames, 2);
    assert_eq!(c.rejected_by_reason.checksum, 1);
    assert_eq!(c.rejected_by_reason.parse, 6);
    assert_eq!(c.device_errors, 1);
    assert_eq!(c.skipped_headers, 1);
    assert_eq!(c.discarded_bytes, "garbage before\r\n".len() as u64);
    assert!(evs.contains(&ImuEvent::DeviceError {
        code: Some(3),
        text: "03".into()
    }));
    // The index counts accepted lines only.
    assert_eq!(
        samples(&evs).iter().map(|x| x.0.index).collect::<Vec<_>>(),
        vec![0, 1]
    );
    let details: Vec<&String> = evs
        .iter()
        .filter_map(|e| match e {
            ImuEvent::Rejected { detail, .. } => Some(detail),
            _ => None,
        })
        .collect();
    assert!(details.iter().any(|d| d.contains("field 6")), "{details:?}");
    assert!(
        details.iter().any(|d| d.contains("needs 11 numbers")),
        "{details:?}"
    );
}

#[test]
fn vnimu_overlong_line_and_truncated_tail() {
    let long = format!("$VNIMU,{}", "1".repeat(vnimu::MAX_LINE + 10));
    let ok = vn_line("VNIMU,0,0,0,1,2,3,4,5,6,7,8");
    let text = format!("{long}{ok}");
    // Decode incrementally so the long line is seen before its end.
    let mut d = VnimuDecoder::new();
    let mut b = BytesMut::new();
    let mut evs = vec![];
    for chunk in text.as_bytes().chunks(64) {
        b.extend_from_slice(chunk);
        while let Some(ev) = d.decode(&mut b).unwrap() {
            evs.push(ev);
        }
    }
    let c = count(&evs);
    assert_eq!(c.frames, 1);
    assert!(c.rejected_by_reason.parse >= 1);
    let evs = events(
        &mut VnimuDecoder::new(),
        format!("{ok}$VNIMU,1,2").as_bytes(),
    );
    let c = count(&evs);
    assert_eq!((c.frames, c.rejected_by_reason.parse), (1, 1));
}

#[test]
fn vnimu_encoder_round_trips_and_writes_uppercase_checksum() {
    let s = Sample {
        index: 0,
        accel_mps2: [0.0123456, -9.806651, 1e-7],
        gyro_radps: [1.23456789, -0.00001234, 0.0],
        temperature_c: 38.25,
    };
    let mut b = BytesMut::new();
    vnimu::encode_line(&s, &mut b);
    let line = std::str::from_utf8(&b).unwrap().to_string();
    assert!(line.starts_with("$VNIMU,") && line.ends_with("\r\n"));
    let cs = &line[line.len() - 4..line.len() - 2];
    assert_eq!(cs, cs.to_uppercase());
    let body = &line[1..line.find('*').unwrap()];
    assert_eq!(
        u8::from_str_radix(cs, 16).unwrap(),
        vnimu::checksum(body.as_bytes())
    );
    let evs = events(&mut ImuDecoder::Vnimu(VnimuDecoder::new()), line.as_bytes());
    let [(r, 0)] = samples(&evs)[..] else {
        panic!("{evs:?}")
    };
    for k in 0..3 {
        assert!((r.accel_mps2[k] - s.accel_mps2[k]).abs() <= 0.5e-6);
        assert!((r.gyro_radps[k] - s.gyro_radps[k]).abs() <= 0.5e-8);
    }
    assert_eq!(r.temperature_c, 38.25);
}
