//! The station's two devices: the table client and the IMU pump task.
//!
//! One task owns each device. The table client task belongs to `table-driver`; the
//! station holds its [`TableHandle`]. The IMU pump task owns the reader's sample
//! channel: it keeps live statistics for the page and forwards every sample, awaiting
//! the channel (never dropping), to the active run. With no run attached it consumes
//! and discards; a built-in simulator at "max" speed is then paced to real time, so an
//! idle station does not spin the simulator at full CPU.
//!
//! Serial devices come and go (`service-contract.md` "Devices come and go"): the
//! station starts with a device absent or unopenable, shows why (`connected: false`,
//! `error`), and tries again every [`RETRY`]; a link that drops (EOF, EIO) goes back to
//! retrying, so re-pointing a `/dev/serial/by-id/…` link reconnects. A run in progress
//! when a device drops ends `failed`: its table handle is pinned to the connection it
//! started on, and the IMU pump closes its sample channel.

use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use table_driver::imu::reader::{LastSample, spawn_reader_with};
use table_driver::imu::{ImuConfig, ImuCounters, ImuCountersSnapshot, Sample};
use table_driver::table::{AxisSel, TableHandle, TableSnapshot};
use table_driver::transport::DeviceSpec;
use tokio::sync::{mpsc, watch};
use tokio::task::JoinHandle;
use tokio_util::sync::CancellationToken;

use crate::config::Config;
use table_driver::sim::Speed;

/// What the built-in simulator exposes to tests: its truth and its fault injection.
pub struct SimSide {
    pub truth: table_driver::sim::SimTruth,
    pub faults: table_driver::sim::FaultHandle,
    pub monitor: table_driver::sim::SimMonitor,
    pub tasks: table_driver::sim::SimTasks,
}

/// Mean of the most recent samples, for the page (the IMU's `live` in `GET /api/station`
/// and in SSE `progress` events).
#[derive(Debug, Clone, Copy, Default, serde::Serialize, utoipa::ToSchema)]
#[schema(as = LiveSample)]
pub struct LiveView {
    pub index: u64,
    pub accel_mps2: [f64; 3],
    pub gyro_radps: [f64; 3],
    pub temperature_c: f64,
}

type Sink = Option<mpsc::Sender<Sample>>;

/// Cloneable handles to the devices.
#[derive(Clone)]
pub struct Devices {
    pub simulated: bool,
    pub table_spec: String,
    pub imu_spec: String,
    pub imu_config: ImuConfig,
    pub table: TableHandle,
    pub imu_counters: Arc<ImuCounters>,
    last_decoded: watch::Receiver<Option<LastSample>>,
    live: Arc<Mutex<Option<LiveView>>>,
    sink: Arc<watch::Sender<Sink>>,
    /// When the station view last queried the table (it queries at most every
    /// [`VIEW_REFRESH`], however many pages poll).
    last_refresh: Arc<Mutex<Option<std::time::Instant>>>,
    /// Why the IMU is not connected (`None` while it is).
    imu_error: Arc<Mutex<Option<String>>>,
}

/// A device's `error` before its first open attempt ended (the table client's too).
const NOT_YET: &str = "not opened yet";

/// How often an absent, unopenable or dropped serial device is tried again.
pub const RETRY: Duration = Duration::from_secs(1);

/// The station view's table refresh period: a little under the 100 ms of the station
/// event stream (`GET /api/station/events`), so each of its events reads the axes afresh.
const VIEW_REFRESH: Duration = Duration::from_millis(90);

impl Devices {
    /// Opens both devices (or the built-in simulator), identifies the table and starts
    /// the IMU pump. An unreachable device is an error naming it.
    pub async fn connect(
        config: &Config,
        sim: Option<table_driver::sim::SimConfig>,
        shutdown: CancellationToken,
    ) -> anyhow::Result<(Devices, Option<SimSide>, Vec<JoinHandle<()>>)> {
        let imu_config = ImuConfig {
            format: config.imu_format,
            rate_hz: config.imu_rate,
            gyro: config.imu_gyro,
        };
        imu_config
            .validate()
            .map_err(|e| anyhow::anyhow!("--imu-rate/--imu-format/--imu-gyro: {e}"))?;
        let table_sim = config.table.is_sim();
        let imu_sim = config.imu.is_sim();
        if table_sim != imu_sim {
            bail!(
                "--table {} and --imu {}: the built-in simulator is one table with its IMU; \
                 use `sim` for both or serial devices for both",
                config.table,
                config.imu
            );
        }
        let mut background = Vec::new();
        let (table, table_task, imu_open, sim_side): (_, _, ImuOpener, _) = if table_sim {
            let (t, i, side, dialect) = spawn_sim(config, sim, imu_config)?;
            let (table, task) = table_driver::table::spawn_dialect(
                t,
                table_driver::table::ClientConfig::default(),
                dialect,
            );
            let identity = tokio::time::timeout(Duration::from_secs(5), table.identify())
                .await
                .map_err(|_| anyhow::anyhow!("built-in simulator: no answer to *IDN? within 5 s"))?
                .context("built-in simulator: *IDN?")?;
            tracing::info!(%identity, "table controller connected");
            let mut once = Some(i);
            let open = Box::new(move || {
                once.take()
                    .ok_or_else(|| "the built-in simulator's IMU link closed".to_string())
            });
            (table, task, open as ImuOpener, Some(side))
        } else {
            let spec = config.table.clone();
            let baud = config.table_baud;
            let (table, task) = table_driver::table::spawn_reconnecting_async(
                move || {
                    let spec = spec.clone();
                    Box::pin(async move { open_table(&spec, baud).await })
                },
                table_driver::table::ClientConfig::default(),
                RETRY,
                table_dialect(config),
            );
            let (path, baud) = serial_path("--imu", &config.imu, config.imu_baud)?;
            let open = Box::new(move || open_serial(&path, baud).map(|io| Box::new(io) as BoxIo));
            (table, task, open as ImuOpener, None)
        };
        background.push(tokio::spawn(async move {
            let _ = table_task.await;
        }));

        let (sink_tx, sink_rx) = watch::channel(None);
        let sink_tx = Arc::new(sink_tx);
        let first_try = table.clone();
        let live = Arc::new(Mutex::new(None));
        let counters = Arc::new(ImuCounters::new());
        counters.set_disconnected();
        let (last_tx, last_sample) = watch::channel(None);
        let imu_error = Arc::new(Mutex::new(Some(NOT_YET.to_string())));
        let pace = (table_sim && config.sim_speed == Speed::Max).then_some(config.imu_rate);
        background.push(tokio::spawn(imu_link(
            ImuLink {
                open: imu_open,
                reconnect: !table_sim,
                config: imu_config,
                counters: counters.clone(),
                last: last_tx,
                sink_tx: sink_tx.clone(),
                error: imu_error.clone(),
            },
            sink_rx,
            live.clone(),
            pace,
            shutdown,
        )));
        // Give both devices their first try (up to 5 s) so that a station whose devices
        // are present reports them connected once it is ready; absent ones keep retrying.
        let deadline = Instant::now() + Duration::from_secs(5);
        while Instant::now() < deadline {
            let table_tried = first_try.snapshot().last_error.as_deref() != Some(NOT_YET);
            let imu_tried = imu_error
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .as_deref()
                != Some(NOT_YET);
            if table_tried && imu_tried {
                break;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        Ok((
            Devices {
                simulated: table_sim,
                table_spec: config.table.to_string(),
                imu_spec: config.imu.to_string(),
                imu_config,
                table,
                imu_counters: counters,
                last_decoded: last_sample,
                live,
                sink: sink_tx,
                last_refresh: Arc::new(Mutex::new(None)),
                imu_error,
            },
            sim_side,
            background,
        ))
    }

    /// Sends every following sample to `tx` (the active run).
    pub fn attach(&self, tx: mpsc::Sender<Sample>) {
        self.sink.send_replace(Some(tx));
    }

    pub fn detach(&self) {
        self.sink.send_replace(None);
    }

    /// Index of the newest sample the IMU reader has decoded (it may still be queued
    /// on its way to the run): the sample clock "now" as far as the station can tell.
    pub fn last_decoded_index(&self) -> Option<u64> {
        self.last_decoded.borrow().map(|l| l.index)
    }

    pub fn imu_counters(&self) -> ImuCountersSnapshot {
        self.imu_counters.snapshot()
    }

    pub fn live(&self) -> Option<LiveView> {
        *self.live.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Why the IMU is not connected, or `None` while it is.
    pub fn imu_error(&self) -> Option<String> {
        if self.imu_counters.is_disconnected() {
            Some(
                self.imu_error
                    .lock()
                    .unwrap_or_else(|e| e.into_inner())
                    .clone()
                    .unwrap_or_else(|| "disconnected".into()),
            )
        } else {
            None
        }
    }

    /// `Err` naming the first device that is disconnected, and why.
    pub fn check_connected(&self) -> Result<(), String> {
        if !self.table.is_connected() {
            let why = self
                .table
                .snapshot()
                .last_error
                .unwrap_or_else(|| "disconnected".into());
            return Err(format!(
                "the table controller ({}) is disconnected: {why}",
                self.table_spec
            ));
        }
        if let Some(why) = self.imu_error() {
            return Err(format!(
                "the IMU ({}) is disconnected: {why}",
                self.imu_spec
            ));
        }
        Ok(())
    }

    /// STOP ALL (ABORT if that fails), then (Acutrol3000) every interlock opened, for
    /// shutdown.
    pub async fn table_stop_all(&self) -> anyhow::Result<()> {
        let stopped =
            match tokio::time::timeout(Duration::from_secs(3), self.table.stop(AxisSel::All)).await
            {
                Ok(Ok(())) => Ok(()),
                _ => tokio::time::timeout(Duration::from_secs(3), self.table.abort())
                    .await
                    .context("ABORT: no reply")
                    .and_then(|r| r.map_err(Into::into)),
            };
        self.release_table().await;
        stopped
    }

    /// The station no longer needs the table servoed: on the Acutrol3000 every
    /// interlock is opened (`TableHandle::release`); logged when that fails.
    pub async fn release_table(&self) {
        release(&self.table).await;
    }

    /// The table's `*IDN?` answer, as text (`None` before one).
    pub fn table_identity(&self) -> Option<String> {
        self.table
            .snapshot()
            .identity
            .as_ref()
            .map(|i| i.to_string())
    }

    /// Both devices as the station view shows them. The table's axes are queried
    /// first (briefly, at most every [`VIEW_REFRESH`]; during a run too, so a spinning
    /// axis shows its angle — the client task serialises these with the procedure's
    /// commands); otherwise, or when the table does not answer, its last known state.
    pub async fn status(&self) -> DevicesStatus {
        let due = {
            let mut last = self.last_refresh.lock().unwrap_or_else(|e| e.into_inner());
            let due = last.is_none_or(|t| t.elapsed() >= VIEW_REFRESH);
            if due {
                *last = Some(std::time::Instant::now());
            }
            due
        };
        if due && self.table.is_connected() {
            let _ = tokio::time::timeout(Duration::from_millis(500), self.table.refresh()).await;
        }
        let table = self.table.snapshot();
        let table_connected = self.table.is_connected();
        let counters = self.imu_counters();
        let live = self.live();
        DevicesStatus {
            simulated: self.simulated,
            table_spec: self.table_spec.clone(),
            table_connected,
            table,
            imu_spec: self.imu_spec.clone(),
            imu_config: self.imu_config,
            imu_error: self.imu_error(),
            live,
            counters,
        }
    }
}

/// The devices at one moment, as [`Devices::status`] reads them.
#[derive(Debug, Clone)]
pub struct DevicesStatus {
    /// The built-in simulator is in use.
    pub simulated: bool,
    /// `--table` as given.
    pub table_spec: String,
    /// The table client's connection.
    pub table_connected: bool,
    /// The table client's last values: identity, last error, axes 1..3.
    pub table: TableSnapshot,
    /// `--imu` as given.
    pub imu_spec: String,
    pub imu_config: ImuConfig,
    /// Why the IMU is not connected (`None` while it is).
    pub imu_error: Option<String>,
    /// The newest live mean, `None` before the first sample.
    pub live: Option<LiveView>,
    pub counters: ImuCountersSnapshot,
}

/// A device's byte stream, whatever carries it.
pub trait Io: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static {}
impl<T: tokio::io::AsyncRead + tokio::io::AsyncWrite + Unpin + Send + 'static> Io for T {}
type BoxIo = Box<dyn Io>;

/// Opens one device line; the error is what the station shows (`error`).
type ImuOpener = Box<dyn FnMut() -> Result<BoxIo, String> + Send>;

fn serial_path(flag: &str, spec: &DeviceSpec, default_baud: u32) -> anyhow::Result<(String, u32)> {
    match spec {
        DeviceSpec::Serial { path, baud, .. } => Ok((path.clone(), baud.unwrap_or(default_baud))),
        DeviceSpec::Sim => bail!("{flag} sim: not a serial device"),
        DeviceSpec::Tcp { .. } => bail!("{flag} {spec}: tcp: is for the table controller only"),
    }
}

/// `--table-dialect` with the framing `--table` gives (`?framing=`, header by default).
pub fn table_dialect(config: &Config) -> table_driver::table::Dialect {
    use table_driver::table::Dialect;
    match config.table_dialect {
        Dialect::Acutrol3000 { .. } => Dialect::Acutrol3000 {
            framing: config.table.framing().unwrap_or_default(),
        },
        d => d,
    }
}

/// Opens the table's line: a serial device or a TCP stream.
async fn open_table(
    spec: &DeviceSpec,
    default_baud: u32,
) -> Result<Box<dyn table_driver::table::LineIo>, String> {
    match spec {
        DeviceSpec::Serial { path, baud, .. } => open_serial(path, baud.unwrap_or(default_baud))
            .map(|io| Box::new(io) as Box<dyn table_driver::table::LineIo>),
        DeviceSpec::Tcp { host, port, .. } => {
            table_driver::transport::open_tcp(host, *port, Duration::from_secs(2))
                .await
                .map(|io| Box::new(io) as Box<dyn table_driver::table::LineIo>)
        }
        DeviceSpec::Sim => Err("sim: not a line".into()),
    }
}

/// Opens every interlock of an Acutrol3000 (nothing on the station's protocol), within
/// 5 s; a failure is logged (the controller has no watchdog: say so loudly).
pub async fn release(table: &TableHandle) {
    if !table.dialect().is_acutrol() {
        return;
    }
    match tokio::time::timeout(Duration::from_secs(5), table.release()).await {
        Ok(Ok(())) => tracing::info!("table: interlocks opened (:MODE:OFF ALL;:INT:OPEN ALL)"),
        Ok(Err(table_driver::table::TableError::Disconnected)) => tracing::warn!(
            "table disconnected: its interlocks are opened when it is connected again"
        ),
        Ok(Err(e)) => {
            tracing::error!(error = %e, "table: opening the interlocks failed; an axis may still be servoed")
        }
        Err(_) => tracing::error!(
            "table: no answer to opening the interlocks within 5 s; an axis may still be servoed"
        ),
    }
}

/// Opens a serial line; the error reads `open PATH: reason`.
fn open_serial(path: &str, baud: u32) -> Result<impl Io, String> {
    table_driver::transport::open_serial(path, baud)
        .map_err(|e| format!("open {path}: {}", e.source))
}

/// The IMU line's settings and shared state, for [`imu_link`].
struct ImuLink {
    open: ImuOpener,
    reconnect: bool,
    config: ImuConfig,
    counters: Arc<ImuCounters>,
    last: watch::Sender<Option<LastSample>>,
    sink_tx: Arc<watch::Sender<Sink>>,
    error: Arc<Mutex<Option<String>>>,
}

/// Owns the IMU line: opens it (again every [`RETRY`] while absent or after it drops,
/// for a serial device), runs a reader on it and pumps its samples. When the line drops
/// the active run's sample channel is closed (the run ends `failed`).
async fn imu_link(
    mut link: ImuLink,
    mut sink: watch::Receiver<Sink>,
    live: Arc<Mutex<Option<LiveView>>>,
    pace_hz: Option<f64>,
    shutdown: CancellationToken,
) {
    let set_error = |e: Option<String>| {
        *link.error.lock().unwrap_or_else(|p| p.into_inner()) = e;
    };
    let mut last_logged: Option<String> = None;
    loop {
        let why = match (link.open)() {
            Ok(io) => {
                let (samples, task) = spawn_reader_with(
                    io,
                    link.config,
                    4096,
                    link.counters.clone(),
                    link.last.clone(),
                );
                set_error(None);
                last_logged = None;
                tracing::info!("IMU connected");
                pump(samples, &mut sink, live.clone(), pace_hz, shutdown.clone()).await;
                if shutdown.is_cancelled() {
                    return;
                }
                // The run (if any) must not go on with samples from another connection.
                link.sink_tx.send_replace(None);
                let why = match task.await {
                    Ok(table_driver::imu::reader::ReaderEnd::Disconnected(e)) => {
                        format!("link lost: {e}")
                    }
                    _ => "link lost: the line closed (EOF)".to_string(),
                };
                link.counters.set_disconnected();
                why
            }
            Err(why) => why,
        };
        if last_logged.as_deref() != Some(why.as_str()) {
            tracing::warn!("IMU not connected: {why}");
            last_logged = Some(why.clone());
        }
        set_error(Some(why));
        if !link.reconnect {
            return;
        }
        tokio::select! {
            _ = tokio::time::sleep(RETRY) => {}
            _ = shutdown.cancelled() => return,
        }
    }
}

/// Starts the built-in simulator with the station's IMU settings and speed.
fn spawn_sim(
    config: &Config,
    sim: Option<table_driver::sim::SimConfig>,
    imu_config: ImuConfig,
) -> anyhow::Result<(BoxIo, BoxIo, SimSide, table_driver::table::Dialect)> {
    let mut cfg = match (sim, &config.sim_config) {
        (Some(c), _) => c,
        (None, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("--sim-config {}", path.display()))?;
            table_driver::sim::SimConfig::from_toml(&text)
                .map_err(|e| anyhow::anyhow!("--sim-config {}: {e}", path.display()))?
        }
        (None, None) => table_driver::sim::SimConfig::default(),
    };
    // The built-in table is wired as `--table-geometry` says unless its own
    // description wires it (`[table.wiring]`).
    if cfg.table.wiring.is_none()
        && let Some(g) = &config.table_geometry
    {
        cfg.set_wiring(g.wiring);
    }
    cfg.format = imu_config.format;
    cfg.rate_hz = imu_config.rate_hz;
    cfg.gyro = imu_config.gyro;
    cfg.speed = config.sim_speed;
    // The built-in controller speaks `--table-dialect`, or the dialect its own
    // description names (`[table] dialect = "acutrol3000"`); the client follows it.
    use table_driver::sim::table_model::SimDialect;
    if config.table_dialect.is_acutrol() {
        cfg.table.dialect = SimDialect::Acutrol3000;
    }
    let dialect = match cfg.table.dialect {
        SimDialect::Acutrol3000 => table_driver::table::Dialect::Acutrol3000 {
            framing: cfg.table.acutrol.framing(),
        },
        SimDialect::Station => table_driver::table::Dialect::Station,
    };
    let h = table_driver::sim::spawn_in_process(cfg)
        .map_err(|e| anyhow::anyhow!("built-in simulator: {e}"))?;
    Ok((
        Box::new(h.table_io),
        Box::new(h.imu_io),
        SimSide {
            truth: h.truth,
            faults: h.faults,
            monitor: h.monitor,
            tasks: h.tasks,
        },
        dialect,
    ))
}

/// Live means are published this often.
const LIVE_EVERY: Duration = Duration::from_millis(100);

async fn pump(
    mut samples: mpsc::Receiver<Sample>,
    sink: &mut watch::Receiver<Sink>,
    live: Arc<Mutex<Option<LiveView>>>,
    pace_hz: Option<f64>,
    shutdown: CancellationToken,
) {
    let mut current: Sink = sink.borrow_and_update().clone();
    let mut sums = LiveSums::default();
    let mut last_publish = Instant::now();
    // (wall time, sample index) at which the idle pacing started.
    let mut idle_since: Option<(Instant, u64)> = None;
    loop {
        let s = tokio::select! {
            s = samples.recv() => s,
            _ = shutdown.cancelled() => return,
        };
        let Some(s) = s else {
            tracing::warn!("IMU link closed: no more samples");
            return;
        };
        sums.add(&s);
        if last_publish.elapsed() >= LIVE_EVERY {
            let v = sums.take(s.index);
            *live.lock().unwrap_or_else(|e| e.into_inner()) = Some(v);
            last_publish = Instant::now();
        }
        if sink.has_changed().unwrap_or(false) {
            current = sink.borrow_and_update().clone();
        }
        if let Some(tx) = &current {
            idle_since = None;
            if tx.send(s).await.is_err() {
                current = None;
            }
            continue;
        }
        if let Some(rate_hz) = pace_hz {
            let (t0, i0) = *idle_since.get_or_insert((Instant::now(), s.index));
            let ahead = (s.index.saturating_sub(i0)) as f64 / rate_hz - t0.elapsed().as_secs_f64();
            if ahead > 0.02 {
                tokio::select! {
                    _ = tokio::time::sleep(Duration::from_secs_f64(ahead)) => {}
                    _ = sink.changed() => { current = sink.borrow_and_update().clone(); }
                    _ = shutdown.cancelled() => return,
                }
            }
        }
    }
}

#[derive(Default)]
struct LiveSums {
    n: u64,
    accel: [f64; 3],
    gyro: [f64; 3],
    temp: f64,
}

impl LiveSums {
    fn add(&mut self, s: &Sample) {
        self.n += 1;
        for c in 0..3 {
            self.accel[c] += s.accel_mps2[c];
            self.gyro[c] += s.gyro_radps[c];
        }
        self.temp += s.temperature_c;
    }

    fn take(&mut self, index: u64) -> LiveView {
        let n = self.n.max(1) as f64;
        let v = LiveView {
            index,
            accel_mps2: self.accel.map(|a| a / n),
            gyro_radps: self.gyro.map(|g| g / n),
            temperature_c: self.temp / n,
        };
        *self = LiveSums::default();
        v
    }
}
