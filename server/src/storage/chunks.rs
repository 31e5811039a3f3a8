//! The stored form of samples: compact chunks of a few thousand samples, bit-exact.
//!
//! A chunk holds consecutive samples of one run, step and attempt (the row around it
//! carries those). Its bytes are engine-neutral (a SQLite `BLOB`, a PostgreSQL `bytea`):
//!
//! ```text
//! u8   format version (1)
//! u32  samples n (little-endian, as everything here)
//! u64  index of the first sample
//! 7 ×  column descriptor (ax, ay, az, gx, gy, gz, temp_c): u8 tag + parameter
//!        1 = float32 word w, value = f64(w) × scale   (f64 scale follows)
//!        2 = decimal, value = ±(m / 10^digits)         (u8 digits follows)
//!        3 = the f64 itself                            (no parameter)
//! zstd frame: the index steps (u64: index − previous index), then each column's
//!   words (u32 for float32, u64 for decimal codes and f64 bits), every column split
//!   into byte planes (all first bytes, then all second bytes, …).
//! ```
//!
//! A [`Sample`] holds SI values in f64 that the IMU decoders made from the device's
//! words: KVH's float32 words times g or the sample rate (`kvh::Frame::to_sample`),
//! `$VNIMU`'s printed decimals parsed. [`encode`] recovers those words for each column
//! of a chunk and keeps them, and only if every value of the column comes back
//! bit-for-bit from them: float32 words with a scale from the caller's [`Hints`] (the
//! run's IMU conversions), else a decimal with the fewest digits, else the f64 bits.
//! So every read gives back exactly the f64 the decoder produced, converted by the same
//! multiplication (or correctly rounded division) every time, and the SI values, the
//! CSV and the Parquet export agree to the bit. ARCHITECTURE.md says why these choices
//! (measured by `cargo bench -p server --bench samples`).

use table_driver::imu::Sample;

/// Samples per stored chunk (the writer's unit; a chunk may hold fewer: the end of a
/// step or of a batch).
pub const CHUNK_SAMPLES: usize = 4096;

/// The largest chunk [`decode`] accepts (a corrupt count never allocates unbounded).
const MAX_SAMPLES: usize = 1 << 20;

const VERSION: u8 = 1;
const FLOAT_COLUMNS: usize = 7;
const HEADER: usize = 1 + 4 + 8;

const TAG_F32: u8 = 1;
const TAG_DECIMAL: u8 = 2;
const TAG_F64: u8 = 3;

/// Largest decimal digits tried (`$VNIMU` prints 4 to 8).
const MAX_DIGITS: u8 = 12;

/// The zstd level of stored chunks (see ARCHITECTURE.md: higher levels gain little on
/// noisy floats and cost ingest time).
pub const ZSTD_LEVEL: i32 = 3;

/// The conversions the IMU decoder applied to float32 words, tried first: the scale
/// of the accelerometer and of the gyro columns (`None`: not float32 words).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Hints {
    pub accel_scale: Option<f64>,
    pub gyro_scale: Option<f64>,
}

impl Hints {
    /// KVH Format A: accelerations in g (× standard gravity), gyro words in rad/s or
    /// radians per sample (× the sample rate).
    pub fn kvh(gyro_delta: bool, rate_hz: f64) -> Hints {
        Hints {
            accel_scale: Some(table_driver::sim::kinematics::STANDARD_GRAVITY),
            gyro_scale: Some(if gyro_delta { rate_hz } else { 1.0 }),
        }
    }
}

/// How one column is stored.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Column {
    /// value = f64(word) × scale.
    F32 { scale: f64 },
    /// value = ±(m / 10^digits), m an integer below 2^53.
    Decimal { digits: u8 },
    /// The f64's bits.
    F64,
}

impl Column {
    fn width(self) -> usize {
        match self {
            Column::F32 { .. } => 4,
            Column::Decimal { .. } | Column::F64 => 8,
        }
    }
}

/// Choices the codec makes, fixed for storage ([`Codec::STORED`]) and varied by the
/// samples bench to measure the alternatives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Codec {
    /// Recover the device's words (else store every value's f64 bits).
    pub words: bool,
    /// Split each column into byte planes before compressing.
    pub split: bool,
    /// zstd level.
    pub level: i32,
}

impl Codec {
    pub const STORED: Codec = Codec {
        words: true,
        split: true,
        level: ZSTD_LEVEL,
    };
}

#[derive(Debug, thiserror::Error)]
pub enum ChunkError {
    #[error("sample chunk: {0}")]
    Corrupt(String),
    #[error("sample chunk: zstd: {0}")]
    Zstd(#[from] std::io::Error),
}

fn corrupt(what: impl Into<String>) -> ChunkError {
    ChunkError::Corrupt(what.into())
}

fn column_values(samples: &[Sample], c: usize) -> impl Iterator<Item = f64> + '_ {
    samples.iter().map(move |s| match c {
        0..=2 => s.accel_mps2[c],
        3..=5 => s.gyro_radps[c - 3],
        _ => s.temperature_c,
    })
}

fn pow10(digits: u8) -> f64 {
    10f64.powi(i32::from(digits))
}

/// The stored word of `v` in column form `col`, if it gives `v` back bit for bit.
fn word(col: Column, v: f64) -> Option<u64> {
    match col {
        Column::F32 { scale } => {
            let w = (v / scale) as f32;
            (f32_value(w.to_bits(), scale).to_bits() == v.to_bits())
                .then_some(u64::from(w.to_bits()))
        }
        Column::Decimal { digits } => {
            let m = (v.abs() * pow10(digits)).round();
            // Below 2^53 (exact as an integer); NaN and infinities are not decimals.
            if m.is_nan() || m >= 9_007_199_254_740_992.0 {
                return None;
            }
            let code = ((m as u64) << 1) | u64::from(v.is_sign_negative());
            (decimal_value(code, digits).to_bits() == v.to_bits()).then_some(code)
        }
        Column::F64 => Some(v.to_bits()),
    }
}

fn f32_value(w: u32, scale: f64) -> f64 {
    f64::from(f32::from_bits(w)) * scale
}

fn decimal_value(code: u64, digits: u8) -> f64 {
    let magnitude = (code >> 1) as f64 / pow10(digits);
    if code & 1 == 1 { -magnitude } else { magnitude }
}

fn value(col: Column, w: u64) -> f64 {
    match col {
        Column::F32 { scale } => f32_value(w as u32, scale),
        Column::Decimal { digits } => decimal_value(w, digits),
        Column::F64 => f64::from_bits(w),
    }
}

/// The first form, in order of preference, that keeps every value of the column.
fn choose(samples: &[Sample], c: usize, hint: Option<f64>, codec: Codec) -> Column {
    if !codec.words {
        return Column::F64;
    }
    let fits = |col: Column| column_values(samples, c).all(|v| word(col, v).is_some());
    let scales = hint.into_iter().chain([1.0]);
    for scale in scales {
        if scale.is_finite() && scale != 0.0 && fits(Column::F32 { scale }) {
            return Column::F32 { scale };
        }
    }
    (0..=MAX_DIGITS)
        .map(|digits| Column::Decimal { digits })
        .find(|&col| fits(col))
        .unwrap_or(Column::F64)
}

/// Appends `words` (each `width` bytes, little-endian) as byte planes or as they are.
fn put_words(out: &mut Vec<u8>, words: &[u64], width: usize, split: bool) {
    if split {
        for b in 0..width {
            out.extend(words.iter().map(|w| (w >> (8 * b)) as u8));
        }
    } else {
        for w in words {
            out.extend_from_slice(&w.to_le_bytes()[..width]);
        }
    }
}

fn get_words(src: &[u8], n: usize, width: usize, split: bool) -> Vec<u64> {
    let mut words = vec![0u64; n];
    if split {
        for b in 0..width {
            for (w, &byte) in words.iter_mut().zip(&src[b * n..(b + 1) * n]) {
                *w |= u64::from(byte) << (8 * b);
            }
        }
    } else {
        for (w, bytes) in words.iter_mut().zip(src.chunks_exact(width)) {
            let mut le = [0u8; 8];
            le[..width].copy_from_slice(bytes);
            *w = u64::from_le_bytes(le);
        }
    }
    words
}

/// Encodes `samples` (at least one) as one chunk with the stored codec.
pub fn encode(samples: &[Sample], hints: Hints) -> Vec<u8> {
    encode_with(samples, hints, Codec::STORED)
}

/// [`encode`] with other choices (the bench's comparison; only [`Codec::STORED`]'s
/// byte layout is flagged in the chunk, so [`decode`] reads those alone).
pub fn encode_with(samples: &[Sample], hints: Hints, codec: Codec) -> Vec<u8> {
    assert!(
        !samples.is_empty() && samples.len() <= MAX_SAMPLES,
        "a chunk holds 1..={MAX_SAMPLES} samples"
    );
    let n = samples.len();
    let mut out = Vec::with_capacity(HEADER + FLOAT_COLUMNS * 9 + n * 20);
    out.push(VERSION);
    out.extend_from_slice(&(n as u32).to_le_bytes());
    out.extend_from_slice(&samples[0].index.to_le_bytes());
    let mut plain = Vec::with_capacity(n * (8 + FLOAT_COLUMNS * 8));
    let mut prev = samples[0].index;
    let steps: Vec<u64> = samples
        .iter()
        .map(|s| {
            let d = s.index.wrapping_sub(prev);
            prev = s.index;
            d
        })
        .collect();
    put_words(&mut plain, &steps, 8, codec.split);
    for c in 0..FLOAT_COLUMNS {
        let hint = match c {
            0..=2 => hints.accel_scale,
            3..=5 => hints.gyro_scale,
            _ => None,
        };
        let col = choose(samples, c, hint, codec);
        match col {
            Column::F32 { scale } => {
                out.push(TAG_F32);
                out.extend_from_slice(&scale.to_le_bytes());
            }
            Column::Decimal { digits } => {
                out.push(TAG_DECIMAL);
                out.push(digits);
            }
            Column::F64 => out.push(TAG_F64),
        }
        let words: Vec<u64> = column_values(samples, c)
            .map(|v| word(col, v).expect("chosen for every value"))
            .collect();
        put_words(&mut plain, &words, col.width(), codec.split);
    }
    let compressed = zstd::bulk::compress(&plain, codec.level).expect("zstd compresses into a Vec");
    out.extend_from_slice(&compressed);
    out
}

/// Decodes a chunk made by [`encode`]: the samples exactly as they were given.
pub fn decode(bytes: &[u8]) -> Result<Vec<Sample>, ChunkError> {
    let take = |at: usize, len: usize| {
        bytes
            .get(at..at + len)
            .ok_or_else(|| corrupt(format!("{} bytes, cut short", bytes.len())))
    };
    if take(0, 1)?[0] != VERSION {
        return Err(corrupt(format!("unknown format version {}", bytes[0])));
    }
    let n = u32::from_le_bytes(take(1, 4)?.try_into().expect("4 bytes")) as usize;
    if n == 0 || n > MAX_SAMPLES {
        return Err(corrupt(format!("{n} samples (1..={MAX_SAMPLES})")));
    }
    let first = u64::from_le_bytes(take(5, 8)?.try_into().expect("8 bytes"));
    let mut at = HEADER;
    let mut cols = [Column::F64; FLOAT_COLUMNS];
    for col in &mut cols {
        *col = match take(at, 1)?[0] {
            TAG_F32 => {
                let scale = f64::from_le_bytes(take(at + 1, 8)?.try_into().expect("8 bytes"));
                at += 9;
                Column::F32 { scale }
            }
            TAG_DECIMAL => {
                let digits = take(at + 1, 1)?[0];
                if digits > MAX_DIGITS {
                    return Err(corrupt(format!("{digits} decimal digits")));
                }
                at += 2;
                Column::Decimal { digits }
            }
            TAG_F64 => {
                at += 1;
                Column::F64
            }
            t => return Err(corrupt(format!("unknown column form {t}"))),
        };
    }
    let expected = n * 8 + cols.iter().map(|c| n * c.width()).sum::<usize>();
    let plain = zstd::bulk::decompress(&bytes[at..], expected)?;
    if plain.len() != expected {
        return Err(corrupt(format!(
            "{} bytes of columns, {expected} expected for {n} samples",
            plain.len()
        )));
    }
    let steps = get_words(&plain[..n * 8], n, 8, true);
    let mut off = n * 8;
    let columns: Vec<Vec<u64>> = cols
        .iter()
        .map(|c| {
            let w = get_words(&plain[off..off + n * c.width()], n, c.width(), true);
            off += n * c.width();
            w
        })
        .collect();
    let mut index = first;
    Ok((0..n)
        .map(|i| {
            index = index.wrapping_add(steps[i]);
            let v = |c: usize| value(cols[c], columns[c][i]);
            Sample {
                index,
                accel_mps2: [v(0), v(1), v(2)],
                gyro_radps: [v(3), v(4), v(5)],
                temperature_c: v(6),
            }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use table_driver::sim::kinematics::STANDARD_GRAVITY;

    /// Samples as the KVH decoder makes them from float32 words.
    fn kvh(n: usize, rate_hz: f64) -> Vec<Sample> {
        let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
        let mut noise = move || {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        (0..n as u64)
            .map(|i| {
                let a = [
                    0.01 + 1e-4 * noise(),
                    0.7 + 1e-4 * noise(),
                    -0.7 + 1e-4 * noise(),
                ];
                let g = [1e-6 * noise(), 1.5e-3 + 1e-6 * noise(), -1e-7 * noise()];
                Sample {
                    index: 1000 + i + (i / 1000) * 3, // a few lost samples
                    accel_mps2: a.map(|a| f64::from(a as f32) * STANDARD_GRAVITY),
                    gyro_radps: g.map(|w| f64::from(w as f32) * rate_hz),
                    temperature_c: f64::from(40 + (i / 2000) as i16),
                }
            })
            .collect()
    }

    fn bits(s: &[Sample]) -> Vec<[u64; 8]> {
        s.iter()
            .map(|s| {
                [
                    s.index,
                    s.accel_mps2[0].to_bits(),
                    s.accel_mps2[1].to_bits(),
                    s.accel_mps2[2].to_bits(),
                    s.gyro_radps[0].to_bits(),
                    s.gyro_radps[1].to_bits(),
                    s.gyro_radps[2].to_bits(),
                    s.temperature_c.to_bits(),
                ]
            })
            .collect()
    }

    #[test]
    fn kvh_words_round_trip_bit_exact_in_about_twenty_bytes_a_sample() {
        let samples = kvh(CHUNK_SAMPLES, 1000.0);
        let chunk = encode(&samples, Hints::kvh(true, 1000.0));
        assert_eq!(bits(&decode(&chunk).unwrap()), bits(&samples));
        // Six float32 words are 24 bytes; their noisy low bytes do not compress.
        let per_sample = chunk.len() as f64 / samples.len() as f64;
        assert!(per_sample < 22.0, "{per_sample} bytes per sample");
        // The float32 words were found, not the f64 bits kept.
        assert_eq!(chunk[HEADER], TAG_F32);
    }

    #[test]
    fn without_hints_or_with_wrong_ones_values_are_still_exact() {
        let samples = kvh(700, 200.0);
        for hints in [Hints::default(), Hints::kvh(true, 1000.0)] {
            assert_eq!(
                bits(&decode(&encode(&samples, hints)).unwrap()),
                bits(&samples)
            );
        }
    }

    #[test]
    fn printed_decimals_are_kept_as_printed_including_negative_zero() {
        // `$VNIMU` values as the decoder parses them from "%+.6f" / "%+.8f" / "%+.2f".
        let samples: Vec<Sample> = (0..3000i64)
            .map(|i| {
                let p = |s: String| s.parse::<f64>().unwrap();
                Sample {
                    index: i as u64,
                    accel_mps2: [
                        p(format!("{:+.6}", 0.123456 + i as f64 * 1e-6)),
                        p(format!("{:+.6}", -9.80665 + (i % 7) as f64 * 1e-6)),
                        p("-0.000000".into()),
                    ],
                    gyro_radps: [
                        p(format!("{:+.8}", (i % 5 - 2) as f64 * 1e-8)),
                        p(format!("{:+.8}", 1.2345678 + i as f64 * 1e-8)),
                        p("+0.00000000".into()),
                    ],
                    temperature_c: p(format!("{:+.2}", 40.0 + (i % 3) as f64 * 0.01)),
                }
            })
            .collect();
        let chunk = encode(&samples, Hints::default());
        assert_eq!(bits(&decode(&chunk).unwrap()), bits(&samples));
        assert!(chunk.len() < samples.len() * 16, "{} bytes", chunk.len());
    }

    #[test]
    fn any_f64_is_kept_exactly() {
        let odd = [
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            -0.0,
            f64::MIN_POSITIVE / 3.0,
            f64::MAX,
            1.0 / 3.0,
            std::f64::consts::PI,
        ];
        let samples: Vec<Sample> = odd
            .iter()
            .enumerate()
            .map(|(i, &v)| Sample {
                index: (u64::MAX - 3).wrapping_add(i as u64), // wraps
                accel_mps2: [v, -v, v * 0.5],
                gyro_radps: [v, v, 1e300],
                temperature_c: v,
            })
            .collect();
        assert_eq!(
            bits(&decode(&encode(&samples, Hints::kvh(true, 1000.0))).unwrap()),
            bits(&samples)
        );
    }

    #[test]
    fn a_partial_chunk_of_one_sample_round_trips() {
        let samples = kvh(1, 1000.0);
        assert_eq!(
            bits(&decode(&encode(&samples, Hints::kvh(true, 1000.0))).unwrap()),
            bits(&samples)
        );
    }

    #[test]
    fn a_damaged_chunk_is_an_error_naming_it_never_a_wrong_sample() {
        let chunk = encode(&kvh(100, 1000.0), Hints::kvh(true, 1000.0));
        for bad in [
            &chunk[..3],
            &chunk[..chunk.len() - 5],
            &[2u8, 1, 0, 0, 0][..],
            &[],
        ] {
            let e = decode(bad).unwrap_err().to_string();
            assert!(e.starts_with("sample chunk:"), "{e}");
        }
        let mut more = chunk.clone();
        more[1] = 101; // claims 101 samples
        assert!(decode(&more).is_err());
    }
}
