//! The IMU reader task: decodes the byte stream into a bounded channel of [`Sample`]s.
//!
//! Never drops a sample: each one is offered with `try_send`; if the channel is full the
//! reader counts it (`consumer_full`) and waits in `send().await`, which in turn stops
//! reading the device (a simulator at "max" speed is paced by this). EOF, EIO (what a
//! closed pty reads as on Linux) or any other read error ends the stream: `disconnected`
//! is set and the channel closes. An IMU that stops streaming without closing the line is
//! seen by the consumer: [`ImuReader::last_sample`] says when the last sample arrived and
//! the consumer applies its own wall-clock timeout.

use std::sync::Arc;
use std::time::Instant;

use futures::StreamExt;
use tokio::io::AsyncRead;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio_util::codec::FramedRead;

use super::{ImuConfig, ImuCounters, ImuDecoder, ImuEvent, Sample};

/// When and which sample the reader last delivered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LastSample {
    pub index: u64,
    /// Host time at which the reader decoded it.
    pub at: Instant,
}

/// Why the reader stopped.
#[derive(Debug)]
pub enum ReaderEnd {
    /// The device stream ended (EOF).
    Eof,
    /// The device went away: EIO (closed pty) or another read error.
    Disconnected(std::io::Error),
    /// The consumer dropped the sample receiver.
    ConsumerClosed,
}

/// Handles of a running reader.
#[derive(Debug)]
pub struct ImuReader {
    /// Decoded samples in order; closes when the stream ends.
    pub samples: mpsc::Receiver<Sample>,
    pub counters: Arc<ImuCounters>,
    /// The last sample delivered (`None` before the first).
    pub last_sample: watch::Receiver<Option<LastSample>>,
    pub task: JoinHandle<ReaderEnd>,
}

/// True for the error a closed pty (or an unplugged USB serial adapter) reads as.
pub fn is_disconnect_error(e: &std::io::Error) -> bool {
    e.raw_os_error() == Some(nix::errno::Errno::EIO as i32)
}

/// Starts the reader task on `io` (a serial port, pty or duplex end).
///
/// # Panics
/// If `config` fails [`ImuConfig::validate`] (validate it first), or `capacity` is 0.
pub fn spawn_reader<R>(io: R, config: ImuConfig, capacity: usize) -> ImuReader
where
    R: AsyncRead + Unpin + Send + 'static,
{
    let counters = Arc::new(ImuCounters::new());
    let (last_tx, last_rx) = watch::channel(None);
    let (samples, task) = spawn_reader_with(io, config, capacity, counters.clone(), last_tx);
    ImuReader {
        samples,
        counters,
        last_sample: last_rx,
        task,
    }
}

/// As [`spawn_reader`], counting into `counters` and publishing the last sample on
/// `last` that outlive this connection (a station that reopens a replugged IMU keeps
/// one set of counters; `disconnected` is cleared when this reader starts).
///
/// # Panics
/// As [`spawn_reader`].
pub fn spawn_reader_with<R>(
    io: R,
    config: ImuConfig,
    capacity: usize,
    counters: Arc<ImuCounters>,
    last: watch::Sender<Option<LastSample>>,
) -> (mpsc::Receiver<Sample>, JoinHandle<ReaderEnd>)
where
    R: AsyncRead + Unpin + Send + 'static,
{
    if let Err(e) = config.validate() {
        panic!("spawn_reader: {e}");
    }
    let (tx, rx) = mpsc::channel(capacity);
    counters.set_connected();
    let task = tokio::spawn(run(io, config, tx, counters, last));
    (rx, task)
}

/// Rejections are logged one by one at first, then every 1000th, so that a broken line
/// at 5 kHz does not flood the log (the counters keep the exact numbers).
fn should_log(n: u64) -> bool {
    n <= 10 || n.is_multiple_of(1000)
}

async fn run<R>(
    io: R,
    config: ImuConfig,
    tx: mpsc::Sender<Sample>,
    counters: Arc<ImuCounters>,
    last: watch::Sender<Option<LastSample>>,
) -> ReaderEnd
where
    R: AsyncRead + Unpin + Send + 'static,
{
    let mut frames = FramedRead::new(io, ImuDecoder::new(&config));
    let mut rejected = 0u64;
    let end = loop {
        let event = match frames.next().await {
            None => break ReaderEnd::Eof,
            Some(Err(e)) => break ReaderEnd::Disconnected(e),
            Some(Ok(ev)) => ev,
        };
        counters.record(&event);
        match event {
            ImuEvent::Sample { sample, lost } => {
                if lost > 0 {
                    tracing::warn!(index = sample.index, lost, "IMU sequence gap: samples lost");
                }
                last.send_replace(Some(LastSample {
                    index: sample.index,
                    at: Instant::now(),
                }));
                match tx.try_send(sample) {
                    Ok(()) => {}
                    Err(mpsc::error::TrySendError::Full(sample)) => {
                        counters.record_consumer_full();
                        if tx.send(sample).await.is_err() {
                            break ReaderEnd::ConsumerClosed;
                        }
                    }
                    Err(mpsc::error::TrySendError::Closed(_)) => break ReaderEnd::ConsumerClosed,
                }
            }
            ImuEvent::Rejected {
                reason,
                lost,
                detail,
            } => {
                rejected += 1;
                if should_log(rejected) {
                    tracing::warn!(%reason, lost, rejected, "IMU frame rejected: {detail}");
                }
            }
            ImuEvent::Skipped { what } => tracing::debug!(what, "IMU message skipped"),
            ImuEvent::DeviceError { .. } => {} // logged by the decoder
            ImuEvent::Discarded { bytes } => {
                tracing::debug!(bytes, "IMU bytes discarded while resynchronising")
            }
        }
    };
    match &end {
        ReaderEnd::Eof => tracing::warn!("IMU stream ended (EOF)"),
        ReaderEnd::Disconnected(e) if is_disconnect_error(e) => {
            tracing::warn!("IMU line closed (EIO): disconnected")
        }
        ReaderEnd::Disconnected(e) => tracing::error!("IMU read error, stream ends: {e}"),
        ReaderEnd::ConsumerClosed => tracing::debug!("IMU sample receiver dropped"),
    }
    if !matches!(end, ReaderEnd::ConsumerClosed) {
        counters.set_disconnected();
    }
    end
}
