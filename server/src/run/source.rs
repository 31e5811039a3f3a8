//! The samples a run consumes (ARCHITECTURE.md "Data flow of a run"): each one logged
//! as it arrives, even while the task awaits the table (the simulator at "max" speed is
//! paced by that consumption). An abort request, the station's shutdown, a closed IMU
//! link or `--imu-timeout-s` without a sample stop the procedure; a silence during
//! which frames were rejected says how many and why.

use std::future::Future;
use std::time::Duration;

use table_driver::imu::{ImuCountersSnapshot, Sample};
use table_driver::table::TableError;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::Stop;
use super::recorder::Recorder;
use crate::devices::Devices;

pub(super) struct SampleSource {
    rx: mpsc::Receiver<Sample>,
    abort: CancellationToken,
    shutdown: CancellationToken,
    timeout_s: f64,
    devices: Devices,
    received: u64,
    last_index: Option<u64>,
    /// IMU counters when the last sample arrived (refreshed every 128 samples), so
    /// that a silence can say how many frames were rejected meanwhile.
    counters: ImuCountersSnapshot,
}

impl SampleSource {
    pub fn new(
        rx: mpsc::Receiver<Sample>,
        abort: CancellationToken,
        shutdown: CancellationToken,
        timeout_s: f64,
        devices: Devices,
    ) -> SampleSource {
        SampleSource {
            rx,
            abort,
            shutdown,
            timeout_s,
            counters: devices.imu_counters(),
            devices,
            received: 0,
            last_index: None,
        }
    }

    /// Index of the last sample consumed.
    pub fn last_index(&self) -> Option<u64> {
        self.last_index
    }

    /// "Now" on the sample clock: the newest sample decoded, which may be ahead of the
    /// last one consumed (samples still queued towards the run were taken earlier).
    pub fn now(&self) -> Option<u64> {
        self.last_index.max(self.devices.last_decoded_index())
    }

    async fn take(&mut self, s: Sample, rec: &mut Recorder) -> Result<(), Stop> {
        rec.log(s).await?;
        self.last_index = Some(s.index);
        self.received += 1;
        if self.received.is_multiple_of(128) {
            self.counters = self.devices.imu_counters();
        }
        Ok(())
    }

    /// The next sample, logged; fails on IMU silence, a closed link, abort or shutdown.
    pub async fn next(&mut self, rec: &mut Recorder) -> Result<Sample, Stop> {
        let s = tokio::select! {
            biased;
            _ = self.abort.cancelled() => return Err(Stop::Aborted),
            _ = self.shutdown.cancelled() => return Err(Stop::Shutdown),
            s = recv(&mut self.rx, self.timeout_s) => s?,
        };
        self.take(s, rec).await?;
        Ok(s)
    }

    /// Awaits a table command while consuming (and logging) IMU samples.
    pub async fn table_op<T>(
        &mut self,
        rec: &mut Recorder,
        what: impl Into<String>,
        fut: impl Future<Output = Result<T, TableError>>,
    ) -> Result<T, Stop> {
        tokio::pin!(fut);
        loop {
            tokio::select! {
                biased;
                _ = self.abort.cancelled() => return Err(Stop::Aborted),
                _ = self.shutdown.cancelled() => return Err(Stop::Shutdown),
                r = &mut fut => {
                    return r.map_err(|source| Stop::Table { what: what.into(), source });
                }
                s = recv(&mut self.rx, self.timeout_s) => {
                    let s = s?;
                    self.take(s, rec).await?;
                }
            }
        }
    }

    /// Awaits `fut` while consuming whatever samples still arrive. The run has ended
    /// (its end is published with its sample count): they are not logged to it.
    pub async fn drain_while<F: Future>(&mut self, fut: F) -> F::Output {
        tokio::pin!(fut);
        let mut imu_ok = true;
        loop {
            tokio::select! {
                biased;
                r = &mut fut => return r,
                s = self.rx.recv(), if imu_ok => match s {
                    Some(_) => {}
                    None => imu_ok = false,
                },
            }
        }
    }

    /// An IMU silence during which frames were rejected says how many and why.
    pub fn explain(&self, e: Stop) -> Stop {
        let Stop::ImuSilent(secs) = e else {
            return e;
        };
        let now = self.devices.imu_counters();
        let rejected = now.rejected.saturating_sub(self.counters.rejected);
        if rejected == 0 {
            return Stop::ImuSilent(secs);
        }
        let (a, b) = (&now.rejected_by_reason, &self.counters.rejected_by_reason);
        let reasons = [
            ("crc", a.crc.saturating_sub(b.crc)),
            ("checksum", a.checksum.saturating_sub(b.checksum)),
            ("parse", a.parse.saturating_sub(b.parse)),
            ("invalid", a.invalid.saturating_sub(b.invalid)),
        ]
        .iter()
        .filter(|(_, n)| *n > 0)
        .map(|(k, n)| format!("{k} {n}"))
        .collect::<Vec<_>>()
        .join(", ");
        Stop::ImuRejecting {
            secs,
            rejected,
            reasons,
        }
    }
}

/// The next sample from the devices, or why there is none.
async fn recv(rx: &mut mpsc::Receiver<Sample>, timeout_s: f64) -> Result<Sample, Stop> {
    match tokio::time::timeout(Duration::from_secs_f64(timeout_s), rx.recv()).await {
        Ok(Some(s)) => Ok(s),
        Ok(None) => Err(Stop::ImuClosed),
        Err(_) => Err(Stop::ImuSilent(timeout_s)),
    }
}
