//! `GET /api/runs/{id}/samples.parquet`: the rows and columns of `samples.csv`, typed,
//! as Apache Parquet (service-contract.md "Samples on disk, and out to the lab's tools").
//!
//! Columns, in the CSV's order: `run`, `step` (null outside any step), `index`,
//! `attempt`, `position` (null outside a step) as int64; `ax`, `ay`, `az` (m/s²), `gx`,
//! `gy`, `gz` (rad/s), `temp_c` (°C), `t_s` (index ÷ the run's IMU rate), `azimuth_deg`
//! (null but for static steps) as float64 — the very f64 values the CSV prints, so
//! they compare equal; `step_kind` (`static` | `rotation`, null outside a step) as a
//! string. Float columns are byte-stream-split and zstd-compressed (no dictionary: noisy
//! floats repeat nothing); the others zstd with dictionaries.
//!
//! [`ParquetSamples`] is pure over sample rows: rows in, file bytes out, one row group
//! ([`ROW_GROUP_ROWS`]) at a time, so an export of any run holds one row group in memory.

use std::collections::HashMap;
use std::sync::Arc;

use arrow_array::builder::{Float64Builder, Int64Builder, StringBuilder};
use arrow_array::{ArrayRef, RecordBatch};
use arrow_schema::{DataType, Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, Encoding, ZstdLevel};
use parquet::file::properties::WriterProperties;
use parquet::schema::types::ColumnPath;

use crate::model::StepRow;
use crate::storage::SampleRow;

/// Rows per row group: about 5 MB of column data in memory while it is built.
pub const ROW_GROUP_ROWS: usize = 64 * 1024;

/// The float columns (byte-stream-split).
const FLOATS: [&str; 9] = [
    "ax",
    "ay",
    "az",
    "gx",
    "gy",
    "gz",
    "temp_c",
    "t_s",
    "azimuth_deg",
];

/// What a row takes from its step (the CSV's last three columns).
#[derive(Debug, Clone)]
struct StepCols {
    kind: String,
    position: i64,
    azimuth_deg: Option<f64>,
}

/// The export's schema, in the CSV's column order.
pub fn schema() -> SchemaRef {
    let int = |name: &str, nullable| Field::new(name, DataType::Int64, nullable);
    let float = |name: &str, nullable| Field::new(name, DataType::Float64, nullable);
    Arc::new(Schema::new(vec![
        int("run", false),
        int("step", true),
        int("index", false),
        float("ax", false),
        float("ay", false),
        float("az", false),
        float("gx", false),
        float("gy", false),
        float("gz", false),
        float("temp_c", false),
        int("attempt", false),
        float("t_s", false),
        Field::new("step_kind", DataType::Utf8, true),
        int("position", true),
        float("azimuth_deg", true),
    ]))
}

fn properties() -> WriterProperties {
    let zstd = Compression::ZSTD(ZstdLevel::try_new(3).expect("a valid zstd level"));
    let mut p = WriterProperties::builder()
        .set_compression(zstd)
        .set_max_row_group_row_count(Some(ROW_GROUP_ROWS));
    for name in FLOATS {
        let col = ColumnPath::from(name);
        p = p
            .set_column_dictionary_enabled(col.clone(), false)
            .set_column_encoding(col, Encoding::BYTE_STREAM_SPLIT);
    }
    p.build()
}

/// Column builders of the row group being filled.
struct Builders {
    run: Int64Builder,
    step: Int64Builder,
    index: Int64Builder,
    floats: [Float64Builder; 7],
    attempt: Int64Builder,
    t_s: Float64Builder,
    step_kind: StringBuilder,
    position: Int64Builder,
    azimuth_deg: Float64Builder,
    rows: usize,
}

impl Builders {
    fn new() -> Builders {
        let f = || Float64Builder::with_capacity(ROW_GROUP_ROWS);
        let i = || Int64Builder::with_capacity(ROW_GROUP_ROWS);
        Builders {
            run: i(),
            step: i(),
            index: i(),
            floats: [f(), f(), f(), f(), f(), f(), f()],
            attempt: i(),
            t_s: f(),
            step_kind: StringBuilder::with_capacity(ROW_GROUP_ROWS, ROW_GROUP_ROWS * 8),
            position: i(),
            azimuth_deg: f(),
            rows: 0,
        }
    }

    fn batch(&mut self, schema: &SchemaRef) -> Result<RecordBatch, arrow_schema::ArrowError> {
        let [ax, ay, az, gx, gy, gz, temp] = &mut self.floats;
        let columns: Vec<ArrayRef> = vec![
            Arc::new(self.run.finish()),
            Arc::new(self.step.finish()),
            Arc::new(self.index.finish()),
            Arc::new(ax.finish()),
            Arc::new(ay.finish()),
            Arc::new(az.finish()),
            Arc::new(gx.finish()),
            Arc::new(gy.finish()),
            Arc::new(gz.finish()),
            Arc::new(temp.finish()),
            Arc::new(self.attempt.finish()),
            Arc::new(self.t_s.finish()),
            Arc::new(self.step_kind.finish()),
            Arc::new(self.position.finish()),
            Arc::new(self.azimuth_deg.finish()),
        ];
        self.rows = 0;
        RecordBatch::try_new(schema.clone(), columns)
    }
}

/// A Parquet file being written from sample rows, handing out its bytes a row group
/// at a time.
pub struct ParquetSamples {
    schema: SchemaRef,
    writer: ArrowWriter<Vec<u8>>,
    builders: Builders,
    steps: HashMap<i64, StepCols>,
    rate_hz: f64,
}

impl ParquetSamples {
    /// A new file for a run measured at `rate_hz` with these steps.
    pub fn new(rate_hz: f64, steps: &[StepRow]) -> parquet::errors::Result<ParquetSamples> {
        let schema = schema();
        let writer = ArrowWriter::try_new(Vec::new(), schema.clone(), Some(properties()))?;
        Ok(ParquetSamples {
            schema,
            writer,
            builders: Builders::new(),
            steps: steps
                .iter()
                .map(|s| {
                    (
                        s.index,
                        StepCols {
                            kind: s.kind.to_string(),
                            position: s.position,
                            azimuth_deg: s.azimuth_deg,
                        },
                    )
                })
                .collect(),
            rate_hz,
        })
    }

    /// Adds a row; returns the file's next bytes when a row group is complete.
    pub fn push(&mut self, r: &SampleRow) -> parquet::errors::Result<Option<Vec<u8>>> {
        let b = &mut self.builders;
        b.run.append_value(r.run_id);
        b.step.append_option(r.step);
        b.index.append_value(r.idx);
        for (f, v) in b
            .floats
            .iter_mut()
            .zip([r.ax, r.ay, r.az, r.gx, r.gy, r.gz, r.temp_c])
        {
            f.append_value(v);
        }
        b.attempt.append_value(r.attempt);
        // As the CSV computes it.
        b.t_s.append_value(r.idx as f64 / self.rate_hz);
        let step = r.step.and_then(|k| self.steps.get(&k));
        b.step_kind.append_option(step.map(|s| s.kind.as_str()));
        b.position.append_option(step.map(|s| s.position));
        b.azimuth_deg
            .append_option(step.and_then(|s| s.azimuth_deg));
        b.rows += 1;
        if b.rows < ROW_GROUP_ROWS {
            return Ok(None);
        }
        self.flush_group().map(Some)
    }

    fn flush_group(&mut self) -> parquet::errors::Result<Vec<u8>> {
        if self.builders.rows > 0 {
            let batch = self.builders.batch(&self.schema)?;
            self.writer.write(&batch)?;
        }
        self.writer.flush()?;
        // The bytes already handed to the Vec: the writer counts offsets itself, so
        // taking them out leaves the file it writes whole.
        Ok(std::mem::take(self.writer.inner_mut()))
    }

    /// Writes the last row group and the footer; the file's remaining bytes.
    pub fn finish(mut self) -> parquet::errors::Result<Vec<u8>> {
        let mut out = self.flush_group()?;
        out.extend(self.writer.into_inner()?);
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{StepKind, StepState};
    use arrow_array::Array;
    use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

    fn row(i: i64) -> SampleRow {
        SampleRow {
            run_id: 7,
            step: (i >= 10).then_some(i / 50_000),
            idx: i,
            ax: 0.1 + i as f64 * 1e-9,
            ay: 1.0 / 3.0,
            az: -9.80665,
            gx: 1e-7 * i as f64,
            gy: -0.0,
            gz: 1.5,
            temp_c: 40.0,
            attempt: 1,
        }
    }

    #[test]
    fn rows_come_back_typed_and_equal_in_row_groups() {
        let steps: Vec<StepRow> = (0..4)
            .map(|k| StepRow {
                index: k,
                position: k + 1,
                gamma_deg: 0.0,
                beta_deg: 0.0,
                kind: if k % 2 == 0 {
                    StepKind::Static
                } else {
                    StepKind::Rotation
                },
                azimuth_deg: (k % 2 == 0).then_some(45.0),
                state: StepState::Done,
                first_index: None,
                last_index: None,
                samples: 0,
                lost: 0,
                stats: None,
            })
            .collect();
        let n = 2 * ROW_GROUP_ROWS as i64 + 123;
        let mut w = ParquetSamples::new(1000.0, &steps).unwrap();
        let mut file = Vec::new();
        let mut pieces = 0;
        for i in 0..n {
            if let Some(bytes) = w.push(&row(i)).unwrap() {
                pieces += 1;
                file.extend(bytes);
            }
        }
        file.extend(w.finish().unwrap());
        assert_eq!(pieces, 2, "a piece per full row group");
        let reader = ParquetRecordBatchReaderBuilder::try_new(bytes::Bytes::from(file))
            .unwrap()
            .build()
            .unwrap();
        let mut i = 0;
        for batch in reader {
            let batch = batch.unwrap();
            let f = |name: &str| {
                batch
                    .column_by_name(name)
                    .unwrap()
                    .as_any()
                    .downcast_ref::<arrow_array::Float64Array>()
                    .unwrap()
                    .clone()
            };
            let (ax, gy, t_s, az) = (f("ax"), f("gy"), f("t_s"), f("azimuth_deg"));
            let kind = batch
                .column_by_name("step_kind")
                .unwrap()
                .as_any()
                .downcast_ref::<arrow_array::StringArray>()
                .unwrap()
                .clone();
            for k in 0..batch.num_rows() {
                let r = row(i);
                assert_eq!(ax.value(k).to_bits(), r.ax.to_bits());
                assert_eq!(gy.value(k).to_bits(), r.gy.to_bits());
                assert_eq!(t_s.value(k).to_bits(), (r.idx as f64 / 1000.0).to_bits());
                match r.step {
                    None => assert!(kind.is_null(k) && az.is_null(k)),
                    Some(s) => {
                        assert_eq!(
                            kind.value(k),
                            if s % 2 == 0 { "static" } else { "rotation" }
                        );
                        assert_eq!(az.is_null(k), s % 2 == 1);
                    }
                }
                i += 1;
            }
        }
        assert_eq!(i, n);
    }
}
