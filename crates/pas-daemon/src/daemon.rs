//! Assembly and life cycle of the daemon: build the plant and the stage from the
//! configuration, start the control, recorder and bridge threads and the tokio server, and
//! on SIGINT/SIGTERM stop in order — stop accepting, let in-flight replies finish, stop the
//! control loop (which puts the plant into its safe state), finish the recording, exit 0.

use crate::bridge::Bridge;
use crate::config::{DaemonConfig, PlantKind};
use crate::control::{ControlLoop, LoopConfig};
use crate::notify;
use crate::recorder::{Recorder, RecorderMsg};
use crate::server::{self, ServerState};
use crate::wire::ToWire;
use anyhow::{anyhow, bail, Context};
use pas_core::stage::{PlantFacts, Stage, StageConfig};
use pas_core::weights::WeightsFile;
use pas_plant::device::DevicePlant;
use pas_plant::sim::SimPlant;
use pas_plant::Plant;
use pas_protocol::{Hello, AXIS_NAMES, PROTOCOL_NAME, PROTOCOL_VERSION};
use std::io::Write;
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// How long connections get to finish their in-flight replies at shutdown.
pub const SHUTDOWN_DRAIN: Duration = Duration::from_secs(3);

/// A start-up failure caused by the configuration or its files (exit code 2), as opposed to
/// a runtime failure (exit code 1).
#[derive(Debug, thiserror::Error)]
#[error("{0:#}")]
pub struct ConfigError(pub anyhow::Error);

/// Loads and validates a weights file for `stage` (the compensator and the learned
/// correction it holds); refuses a file that does not validate or was made for another
/// workspace.
pub fn load_weights_file(path: &Path, stage: &Stage) -> anyhow::Result<pas_core::stage::Weights> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read weights file {}", path.display()))?;
    let doc = WeightsFile::parse(&text)
        .map_err(|e| anyhow!("invalid weights file {}: {e}", path.display()))?;
    let ws = stage.config().workspace;
    if doc.workspace() != &ws {
        bail!(
            "weights file {} was made for workspace {:?}, the stage uses {:?}",
            path.display(),
            doc.workspace(),
            ws
        );
    }
    doc.into_weights()
        .map_err(|e| anyhow!("invalid weights file {}: {e}", path.display()))
}

fn build_plant(cfg: &DaemonConfig) -> anyhow::Result<Box<dyn Plant>> {
    let period_s = cfg.period_ns() as f64 * 1e-9;
    match cfg.plant.backend {
        PlantKind::Sim => Ok(Box::new(
            SimPlant::try_new(&cfg.plant.sim, period_s, cfg.seed)
                .map_err(|e| anyhow!("invalid [plant.sim]: {e}"))?,
        )),
        PlantKind::Device => Ok(Box::new(
            DevicePlant::open(&cfg.plant.device)
                .map_err(|e| anyhow!("cannot open the device plant: {e}"))?,
        )),
    }
}

/// The stage settings for `cfg`'s plant. The device backend writes its safe duty at open,
/// so the stage starts from that duty: starting from the configured `initial_duty` (0 by
/// default, the simulator's start) would step the real actuator on the first tick.
fn stage_config(cfg: &DaemonConfig, facts: &PlantFacts) -> StageConfig {
    let mut stage = cfg.stage.clone();
    if cfg.plant.backend == PlantKind::Device {
        stage.initial_duty = facts.safe_duty[0];
    }
    stage
}

/// Runs the daemon until SIGINT or SIGTERM. `Err(ConfigError)` means the configuration or a
/// file it names is unusable.
pub fn run(cfg: DaemonConfig) -> anyhow::Result<()> {
    run_until(cfg, shutdown_signal(), |addr| {
        // The one line on stdout: tests and scripts parse it to find a port chosen with :0.
        println!("pas-daemon listening on {addr}");
        let _ = std::io::stdout().flush();
    })
}

/// Runs the daemon until `shutdown` resolves (in-process use: benchmarks, embedding);
/// `on_listening` gets the bound address once the server accepts connections.
pub fn run_until(
    cfg: DaemonConfig,
    shutdown: impl std::future::Future<Output = ()>,
    on_listening: impl FnOnce(std::net::SocketAddr),
) -> anyhow::Result<()> {
    let token = cfg.read_token().map_err(ConfigError)?;
    cfg.stage
        .validate()
        .map_err(|e| ConfigError(anyhow!("invalid [stage]: {e}")))?;
    let plant = build_plant(&cfg).map_err(ConfigError)?;
    let plant_name = plant.name();
    let facts = plant.facts();
    let mut stage = Stage::new(&stage_config(&cfg, &facts), facts, cfg.seed);
    stage.require_reference(plant.needs_reference());
    let encoder_max_speed_um_per_s = stage.config().encoder_max_speed_um_per_s;
    let reference_default_timeout_s = pas_protocol::reference::default_reference_timeout_s(
        stage.config().reference.longest_run_s(),
    );
    if let Some(path) = &cfg.weights {
        let weights = load_weights_file(path, &stage).map_err(ConfigError)?;
        stage
            .load_all_weights(weights)
            .map_err(|e| ConfigError(anyhow!("cannot load weights {}: {e}", path.display())))?;
        eprintln!("pas-daemon: loaded weights from {}", path.display());
    }
    let record_dir = std::path::absolute(&cfg.record_dir)
        .with_context(|| format!("record dir {}", cfg.record_dir.display()))?;
    let state_dir = std::path::absolute(&cfg.state_dir)
        .with_context(|| format!("state dir {}", cfg.state_dir.display()))?;
    for name in [crate::state::WEIGHTS_FILE, pas_protocol::PARAMS_FILE] {
        match crate::state::remove_stale_temporaries(&state_dir, name) {
            Ok(0) => {}
            Ok(n) => eprintln!(
                "pas-daemon: removed {n} temporary file(s) of interrupted saves from {}",
                state_dir.display()
            ),
            Err(e) => eprintln!(
                "pas-daemon: cannot clear temporaries of interrupted saves in {}: {e}",
                state_dir.display()
            ),
        }
    }
    match crate::identify::reapply(&state_dir, &mut stage) {
        Ok(axes) if axes.is_empty() => {}
        Ok(axes) => eprintln!(
            "pas-daemon: applied the identification kept in {} (axes {axes:?})",
            state_dir.join(crate::identify::IDENTIFY_FILE).display()
        ),
        Err(e) => return Err(ConfigError(e).into()),
    }
    // Saved runtime parameters last: they override the config and the identification.
    let chosen_params = match crate::params::reapply(&state_dir, &mut stage) {
        Ok(r) => {
            if r.applied > 0 {
                eprintln!(
                    "pas-daemon: applied {} saved parameter(s) from {}",
                    r.applied,
                    state_dir.join(pas_protocol::PARAMS_FILE).display()
                );
            }
            crate::params::Chosen::new(r.named)
        }
        Err(e) => return Err(ConfigError(e).into()),
    };
    // The start-up settings' events (saved parameters, an applied identification) have no
    // listener yet, and more of them than the stage's event queue holds would push out the
    // oldest at the first ticks: they are dropped here, their effect is in the first snapshot.
    stage.discard_events();
    let param_facts = stage.range_facts();
    let workspace = cfg.stage.workspace;

    let (lp, ends) = ControlLoop::new(
        plant,
        stage,
        LoopConfig {
            period_ns: cfg.period_ns(),
            stall_fault_ns: (cfg.plant.backend == PlantKind::Device)
                .then(|| (cfg.stall_fault_ms * 1e6).round() as u64),
            sample_ring: cfg.recorder.ring_capacity,
        },
    );
    let loop_shared = ends.shared.clone();
    let (control, rt_status) = lp
        .spawn(cfg.rt.clone())
        .context("cannot start the control thread")?;
    eprintln!("pas-daemon: real-time settings: {}", rt_summary(&rt_status));
    for note in &rt_status.notes {
        eprintln!("pas-daemon: real-time setting not obtained: {note}");
    }

    let (rec_tx, rec_rx) = std::sync::mpsc::channel();
    let (recorder, recorder_shared) = Recorder::new(
        ends.samples,
        rec_rx,
        loop_shared.clone(),
        cfg.recorder.flush_interval_s,
    );
    let (streamer, streams) =
        crate::stream::Streamer::new(ends.stream, loop_shared.clone(), cfg.rate_hz);
    streamer
        .spawn()
        .context("cannot start the sample stream thread")?;
    let recorder = recorder
        .with_compression(cfg.recorder.compression)
        .spawn()
        .context("cannot start the recorder thread")?;

    // The bridge owns the control thread's snapshot and republishes it, in order with the
    // replies and events, on this watch.
    let mut snapshot_reader = ends.snapshot;
    let (snapshot_tx, snapshot) = tokio::sync::watch::channel(snapshot_reader.read());
    let (bridge_tx, bridge_rx) = std::sync::mpsc::channel();
    let (events_tx, _) = tokio::sync::broadcast::channel(1024);
    let bridge_stop = Arc::new(AtomicBool::new(false));
    let bridge = Bridge::new(
        ends.commands,
        ends.weights_in,
        ends.waves_in,
        ends.out,
        ends.weights_out,
        ends.sweep_out,
        bridge_rx,
        events_tx.clone(),
        rec_tx.clone(),
        snapshot_reader,
        snapshot_tx,
        bridge_stop.clone(),
    )
    .spawn()
    .context("cannot start the bridge thread")?;

    let hello = Hello {
        protocol: PROTOCOL_NAME.into(),
        protocol_version: PROTOCOL_VERSION,
        daemon_version: env!("CARGO_PKG_VERSION").into(),
        axes: AXIS_NAMES.iter().map(|s| s.to_string()).collect(),
        workspace: workspace.to_wire(),
        rate_hz: cfg.rate_hz,
        auth_required: token.is_some(),
    };
    let loop_window = Arc::new(crate::loop_window::LoopWindow::new(loop_shared.clone()));
    let state = Arc::new(ServerState {
        hello_line: serde_json::to_string(&hello)?,
        auth: token.map(crate::auth::Auth::new),
        bridge: bridge_tx,
        snapshot,
        loop_shared: loop_shared.clone(),
        param_facts,
        chosen_params,
        resolution_um: facts.resolution_um,
        encoder_max_speed_um_per_s,
        reference_default_timeout_s,
        loop_window: loop_window.clone(),
        rt: rt_status,
        events: events_tx,
        streams,
        recorder: rec_tx.clone(),
        recorder_shared,
        lease: Mutex::new(None),
        clients: AtomicUsize::new(0),
        workspace,
        rate_hz: cfg.rate_hz,
        record_dir,
        state_dir,
        plant_name,
        max_clients: cfg.max_clients,
        shutting_down: AtomicBool::new(false),
        nn_seed: cfg.seed,
        config: cfg.server.clone(),
        stall_fault_ms: (cfg.plant.backend == PlantKind::Device).then_some(cfg.stall_fault_ms),
        stops: tokio::sync::watch::channel(0).0,
    });

    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .thread_name("pas-server")
        .build()
        .context("cannot start the async runtime")?;
    let served = runtime.block_on(async {
        // Serve only once the bridge republishes the loop's state (a snapshot after a tick),
        // so the first `status` shows what the plant reads.
        let mut published = state.snapshot.clone();
        match tokio::time::timeout(
            std::time::Duration::from_secs(5),
            published.wait_for(|s| s.ticks > 0),
        )
        .await
        {
            Ok(Ok(_)) => {}
            _ => bail!("the control loop published no state within 5 s"),
        }
        let listener = tokio::net::TcpListener::bind(cfg.listen)
            .await
            .with_context(|| format!("cannot listen on {}", cfg.listen))?;
        let addr = listener.local_addr()?;
        on_listening(addr);
        eprintln!(
            "pas-daemon: {} plant at {} Hz, workspace {:?}..{:?} µm",
            plant_name, cfg.rate_hz, workspace.min_um, workspace.max_um
        );
        if let Err(e) = notify::notify("READY=1") {
            eprintln!("pas-daemon: sd_notify READY=1: {e}");
        }
        tokio::spawn(log_stalls(loop_shared.clone()));
        tokio::spawn(crate::loop_window::run_sampler(loop_window));
        if let Some(interval) = notify::watchdog_interval() {
            let shared = loop_shared.clone();
            tokio::spawn(async move {
                let mut watch = LoopWatch::new(shared.stats.ticks());
                let mut t = tokio::time::interval(interval / 2);
                loop {
                    t.tick().await;
                    if watch.alive(shared.stats.ticks()) {
                        let _ = notify::notify("WATCHDOG=1");
                    }
                }
            });
        }
        server::run(listener, state.clone(), shutdown, SHUTDOWN_DRAIN).await;
        anyhow::Ok(())
    });
    let _ = notify::notify("STOPPING=1");
    drop(runtime);
    drop(state);

    // Stop the control loop (it writes the plant's safe state on its way out), then the
    // bridge (forwarding the last events), then the recorder (finishing the file).
    loop_shared.stop.store(true, Ordering::Relaxed);
    let control_result = control.join();
    bridge_stop.store(true, Ordering::Relaxed);
    let _ = bridge.join();
    let _ = rec_tx.send(RecorderMsg::Shutdown);
    let _ = recorder.join();
    if control_result.is_err() {
        bail!("the control thread panicked");
    }
    served?;
    eprintln!(
        "pas-daemon: stopped after {} ticks ({} missed deadlines)",
        loop_shared.stats.ticks(),
        loop_shared.stats.missed_deadlines()
    );
    Ok(())
}

/// The systemd watchdog's judgement of the control loop: only a loop that is still ticking
/// is reported alive, so a stalled loop (a hung plant read, a blocked control thread) lets
/// the watchdog expire and systemd restart the daemon, although the server still answers.
struct LoopWatch {
    last_ticks: u64,
}

impl LoopWatch {
    fn new(ticks: u64) -> LoopWatch {
        LoopWatch { last_ticks: ticks }
    }

    /// Whether the loop ticked since the last look (then `WATCHDOG=1` is sent).
    fn alive(&mut self, ticks: u64) -> bool {
        let alive = ticks != self.last_ticks;
        self.last_ticks = ticks;
        alive
    }
}

/// Logs the control loop's stalls from here (the control thread never logs): every new
/// stall of at least 1 ms since the last look, with the longest so far.
async fn log_stalls(shared: Arc<crate::control::LoopShared>) {
    let mut seen = shared.stats.stalls();
    let mut t = tokio::time::interval(Duration::from_millis(500));
    loop {
        t.tick().await;
        let now = shared.stats.stalls();
        if now != seen {
            eprintln!(
                "pas-daemon: the host stalled the control loop {} time(s) for 1 ms or more \
                 ({now} since start, longest {:.1} ms, {} deadlines missed since start)",
                now - seen,
                shared.stats.longest_stall_ns() as f64 * 1e-6,
                shared.stats.missed_deadlines()
            );
            seen = now;
        }
    }
}

async fn shutdown_signal() {
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = match signal(SignalKind::terminate()) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("pas-daemon: cannot watch SIGTERM: {e}");
            return std::future::pending().await;
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => eprintln!("pas-daemon: SIGINT, stopping"),
        _ = term.recv() => eprintln!("pas-daemon: SIGTERM, stopping"),
    }
}

/// One log line of the real-time settings the control thread obtained (what `status.rt`
/// says), so that the journal shows them whether or not each was obtained.
fn rt_summary(rt: &pas_protocol::results::RtStatus) -> String {
    let or_none = |v: Option<String>| v.unwrap_or_else(|| "none".into());
    format!(
        "SCHED_FIFO priority {}, cpu {}, mlockall {}, timer slack {} ns, spin {} µs, \
         cpu_dma_latency {} µs",
        or_none(rt.sched_fifo_priority.map(|p| p.to_string())),
        or_none(rt.cpu.map(|c| c.to_string())),
        if rt.mlockall { "on" } else { "off" },
        or_none(rt.timer_slack_ns.map(|t| t.to_string())),
        rt.spin_us,
        or_none(rt.cpu_dma_latency_us.map(|t| t.to_string())),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The watchdog is fed while the real control loop ticks and withheld while it stalls
    /// (no tick between two looks), and fed again once it ticks.
    #[test]
    fn the_watchdog_is_withheld_while_the_loop_stalls() {
        let (mut lp, ends) = crate::control::sim_loop(100_000, 16, 3);
        let stats = &ends.shared.stats;
        let mut watch = LoopWatch::new(stats.ticks());
        lp.run_ticks(3);
        assert!(watch.alive(stats.ticks()), "ticking");
        // The loop stalls: no tick between looks.
        assert!(!watch.alive(stats.ticks()), "stalled, first look");
        assert!(!watch.alive(stats.ticks()), "still stalled");
        lp.run_ticks(1);
        assert!(watch.alive(stats.ticks()), "ticking again");
    }
}
