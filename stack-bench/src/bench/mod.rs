//! `supervisor bench`: every latency figure of the stack next to the floor it cannot beat, measured in one run.
//!
//! One after another (never overlapping: they would perturb each other), each for `--duration` seconds:
//! 1. the floor: a thread on an absolute 1 kHz grid at the stack's SCHED_FIFO priority, pinned to the stack's
//!    core, its lateness measured as cyclictest measures it ([`floor`]); then cyclictest itself when installed
//!    ([`cyclictest`]);
//! 2. raw iceoryx2 between two pinned processes: the event ping-pong at 1 kHz and the busy-poll ping-pong
//!    ([`pingpong`]; the peer is this binary re-executed as the hidden `supervisor bench-peer`);
//! 3. the stack in realtime mode on the scenario (the paper's by default), as `supervisor run` runs it.
//!
//! It prints one percentile table and the targets' ratios ([`targets`]: PASS or FAIL, the exit code does not
//! depend on them), and writes into the output folder: `bench.hlog` (HdrHistogram V2 interval log of 1 and 2),
//! `stack/` (the stack run's `latency.hlog`, `summary.json`, `telemetry.csv`, figures), `bench.json` (every
//! percentile in us, the ratios, the machine), and the percentile plots `bench_percentiles.svg`,
//! `floor_vs_stack.svg` and `stack_hops.svg`. `--variants` adds the scheduling variants ([`variants`]).
//!
//! Under load (both cores busy), as the README says: `stress-ng --cpu 2 --timeout 70s & supervisor bench
//! --duration 60`.

mod cyclictest;
mod machine;
mod report;
mod targets;
mod variants;

use stack_supervisor::setup::StackSection;
use std::path::{Path, PathBuf};
use std::time::SystemTime;

use clap::Args;
use control_scenario::scenario::Scenario;
use hdrhistogram::Histogram;
use stack_rt::{monotonic_ns, CoreKeeper, RtRequest, StackSettings, StopSignal, NS_PER_MS, NS_PER_S, NS_PER_US};

use crate::pingpong::{self, run_pingpong, PeerLauncher, PingPongMode, PingPongRun, PingPongSpec, RoundTrip, Until};
pub use crate::pingpong::{run_peer, PeerArgs, PingPongError};
use control_scenario::scenario::ScenarioLoadError;
use machine::{cpu_times, load_average, load_average_text, utc_now_text, Contention, CpuTimes, Machine};
use stack_analysis::summary::WriteError;
use stack_doctor::floor;
use stack_rt::StopSignalCreateError;
use stack_supervisor::setup::OutputDirError;
use stack_supervisor::setup::{output_dir, ScenarioChoice};
use stack_supervisor::stack::children::BinDirError;
use stack_supervisor::stack::StackError;
use stack_supervisor::stack::StackOptions;
use stack_supervisor::stack::StackRun;
use stack_telemetry::latency::{self, HistId, LatencySet, LatencySetCreateError};

/// Histogram of the floor thread's lateness in `bench.hlog`.
pub const FLOOR_THREAD: &str = "floor_thread";
/// Histogram of the floor thread's lateness with the plant's pre-wake spin in `bench.hlog`.
pub const FLOOR_PRE_WAKE: &str = "floor_thread_pre_wake";
/// Histogram of cyclictest's lateness in `bench.hlog`.
pub const FLOOR_CYCLICTEST: &str = "floor_cyclictest";
/// Histogram of the event ping-pong's round trips in `bench.hlog`.
pub const EVENT_ROUND_TRIP: &str = "iox2_event_round_trip";
/// Histogram of the busy-poll ping-pong's round trips in `bench.hlog`.
pub const BUSY_POLL_ROUND_TRIP: &str = "iox2_busy_poll_round_trip";
/// The histograms of `bench.hlog`, in log order.
const BENCH_HISTOGRAMS: &[&str] =
    &[FLOOR_THREAD, FLOOR_PRE_WAKE, FLOOR_CYCLICTEST, EVENT_ROUND_TRIP, BUSY_POLL_ROUND_TRIP];

/// The stack's hop histograms, with their table labels.
const HOPS: &[(&str, &str)] = &[
    (latency::HOP_STATE_TO_OBSERVER, "stack hop state -> observer"),
    (latency::HOP_STATE_TO_CONTROLLER, "stack hop state -> controller"),
    (latency::HOP_ESTIMATE_TO_CONTROLLER, "stack hop estimate -> controller"),
    (latency::HOP_COMMAND_TO_SUPERVISOR, "stack hop command -> supervisor"),
    (latency::HOP_ACTUATOR_TO_PLANT, "stack hop actuator -> plant"),
];

/// Pause between two measurements, so that one's tail does not run into the next.
const SETTLE_MS: u64 = 300;
/// The clock of every measurement: 1 kHz.
const PERIOD_NS: u64 = NS_PER_MS;

/// `supervisor bench`'s command line.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// Seconds per measurement (floor, cyclictest, two ping-pongs, the stack, each variant); 60 for a report.
    #[arg(long, value_name = "S", default_value_t = 10.0)]
    pub duration: f64,
    /// Output folder (default: runs/bench-<time>).
    #[arg(long, value_name = "DIR")]
    pub out: Option<PathBuf>,
    /// The floor threads and the stack run interleaved in this many slices of duration / rounds each.
    #[arg(long, value_name = "N", default_value_t = 4, value_parser = clap::value_parser!(u32).range(1..=100))]
    pub rounds: u32,
    /// Also run the stack and the floor under scheduling variants: SCHED_FIFO / SCHED_OTHER, pinned /
    /// unpinned, one core / two cores.
    #[arg(long)]
    pub variants: bool,
    /// A scenario TOML file (default: the paper scenario); its [stack] section sets the cores and priority.
    #[arg(long, value_name = "FILE")]
    pub scenario: Option<PathBuf>,
    /// Where plant-proc, observer-proc and controller-proc are (default: beside this executable).
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Instead: one realtime run this long (30m, 1h) of a periodic trajectory (--scenario, default panda), with
    /// the resident memory of every process sampled every 5 s: its RSS over time and its growth from minute 1.
    #[arg(long, value_name = "DURATION")]
    pub soak: Option<String>,
    /// With --soak: more arguments of the soak's `supervisor run`, after `--` (e.g. `-- --zenoh tcp/127.0.0.1:7447`).
    #[arg(last = true, value_name = "RUN ARGS")]
    pub soak_run_args: Vec<String>,
    /// Instead: the highest control rate this machine holds. One realtime run of --duration at each rate (Hz;
    /// default 1000,2000,4000,8000), the [stack] deadlines scaled with the period; the ceiling is the highest rate
    /// held (the grid kept, no lost cycle, no miss put down to the stack) with every rate below it.
    #[arg(long, value_name = "HZ", value_delimiter = ',', num_args = 0..)]
    pub rates: Option<Vec<u32>>,
}

/// Why `supervisor bench` stopped without its report.
#[derive(Debug, thiserror::Error)]
pub enum BenchError {
    #[error("--duration {0}: must be between 1 and 3600 s")]
    Duration(f64),
    #[error(
        "--rounds {rounds} with --duration {duration}: each round's slice would be under 1 s; use fewer rounds or a longer duration"
    )]
    SliceTooShort { rounds: u32, duration: f64 },
    #[error(transparent)]
    Scenario(#[from] ScenarioLoadError),
    #[error("a stack slice of {slice_s} s: {source}")]
    Slice {
        slice_s: f64,
        #[source]
        source: ScenarioLoadError,
    },
    #[error("variant scenario: {0}")]
    Variant(#[source] ScenarioLoadError),
    #[error(transparent)]
    BinDir(#[from] BinDirError),
    #[error(transparent)]
    Soak(#[from] stack_faults::soak::SoakError),
    #[error(transparent)]
    Rates(#[from] crate::rates::RatesError),
    #[error("soak: a process's memory grew by the target or more, or the run did not record every cycle (see above)")]
    SoakFailed,
    #[error("plant-proc not found in {} (build the workspace first: cargo build --release --workspace)", dir.display())]
    NoChildren { dir: PathBuf },
    #[error(transparent)]
    OutputDir(#[from] OutputDirError),
    #[error("{}: {source}", path.display())]
    Canonicalize {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("creating {}: {source}", path.display())]
    CreateDir {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("stop handler: {0}")]
    StopHandler(#[from] StopSignalCreateError),
    #[error("histograms: {0}")]
    Histograms(#[from] LatencySetCreateError),
    #[error("histogram {0} missing")]
    MissingHistogram(String),
    #[error("creating {}: {source}", path.display())]
    CreateLog {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing {}: {source}", path.display())]
    WriteLog {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Write(#[from] WriteError),
    #[error(transparent)]
    Floor(#[from] floor::FloorError),
    #[error(transparent)]
    PingPong(#[from] PingPongError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error("starting the stack thread: {0}")]
    StackThread(#[source] std::io::Error),
    #[error("the stack thread panicked")]
    StackThreadPanicked,
    #[error("no floor round ran")]
    NoFloorRound,
    #[error("no stack round ran")]
    NoStackRound,
    #[error("stopped")]
    Stopped,
}

/// `supervisor bench-peer`: the far end of the ping-pong.
pub fn peer_command(args: &PeerArgs) -> Result<(), PingPongError> {
    run_peer(args)
}

/// Sleeps between two measurements.
fn settle() {
    std::thread::sleep(std::time::Duration::from_millis(SETTLE_MS));
}

// ------------------------------------------------------------------------------------------------------------
// The interval log of the bench's own histograms
// ------------------------------------------------------------------------------------------------------------

/// A [`LatencySet`] fed after the fact (samples carry their time) or live, closing an interval every second and
/// at every phase boundary, written to one interval log file at the end.
pub(crate) struct IntervalLog {
    pub set: LatencySet,
    path: PathBuf,
    interval_start_ns: u64,
}

impl IntervalLog {
    pub fn create(path: &Path, names: &[&str]) -> Result<IntervalLog, BenchError> {
        let start_ns = monotonic_ns();
        let set = LatencySet::new(names, start_ns, SystemTime::now())?;
        Ok(IntervalLog { set, path: path.to_path_buf(), interval_start_ns: start_ns })
    }

    /// Closes the open interval at `at_ns` (if any time passed since it opened).
    pub fn close_at(&mut self, at_ns: u64) {
        if at_ns > self.interval_start_ns {
            // A histogram that cannot be serialized is missing from the log; its samples stay in the totals.
            let _ = self.set.tick_interval(at_ns);
            self.interval_start_ns = at_ns;
        }
    }

    /// Records `value_ns` taken at `at_ns`, closing the open interval first when it is a second old.
    #[inline]
    pub fn record(&mut self, id: HistId, at_ns: u64, value_ns: u64) {
        if at_ns >= self.interval_start_ns + NS_PER_S {
            self.close_at(at_ns);
        }
        self.set.record(id, value_ns);
    }

    /// Logs a phase's timed samples `(at_ns, value_ns)`, kept in memory while it ran, in one-second intervals
    /// from `phase_start_ns` to now.
    pub fn record_phase(&mut self, id: HistId, phase_start_ns: u64, samples: &[(u64, u64)]) {
        self.close_at(phase_start_ns);
        for &(at_ns, value_ns) in samples {
            self.record(id, at_ns, value_ns);
        }
        self.close_at(monotonic_ns());
    }

    /// Closes the last interval and writes the log.
    pub fn finish(&mut self) -> Result<(), BenchError> {
        self.close_at(monotonic_ns());
        let mut file = std::fs::File::create(&self.path)
            .map_err(|source| BenchError::CreateLog { path: self.path.clone(), source })?;
        self.set.drain_log(&mut file).map_err(|source| BenchError::WriteLog { path: self.path.clone(), source })
    }
}

// ------------------------------------------------------------------------------------------------------------
// The stack
// ------------------------------------------------------------------------------------------------------------

/// One realtime run of the stack on a thread of its own (its gate loop pins and prioritises the thread it runs
/// on, which must not be this one). Writes the run's scenario, logs and `latency.hlog` into `out_dir`.
pub(crate) fn run_stack_once(
    scenario: &Scenario,
    out_dir: &Path,
    bin_dir: &Path,
    realtime_setup: bool,
    pin: bool,
    stop: &StopSignal,
) -> Result<StackRun, BenchError> {
    let options = stack_options(scenario, out_dir, bin_dir, realtime_setup, pin)?;
    run_stack_thread(&options, stop)
}

fn stack_options(
    scenario: &Scenario,
    out_dir: &Path,
    bin_dir: &Path,
    realtime_setup: bool,
    pin: bool,
) -> Result<StackOptions, BenchError> {
    std::fs::create_dir_all(out_dir).map_err(|source| BenchError::CreateDir { path: out_dir.to_path_buf(), source })?;
    let budget = latency::Budget::default_budget();
    Ok(StackOptions {
        scenario: scenario.clone(),
        mode: stack_rt::child::Mode::Realtime,
        out_dir: out_dir.to_path_buf(),
        budget,
        injections: Vec::new(),
        recorder_stalls: Vec::new(),
        hostile: Vec::new(),
        bin_dir: bin_dir.to_path_buf(),
        realtime_setup,
        restart: true,
        pin,
        rotation: None,
        live_line: false,
        watch: None,
        external: [false; 3],
        external_timeout: std::time::Duration::from_secs(30),
    })
}

fn run_stack_thread(options: &StackOptions, stop: &StopSignal) -> Result<StackRun, BenchError> {
    std::thread::scope(|scope| {
        let run = std::thread::Builder::new()
            .name("bench-stack".into())
            .spawn_scoped(scope, || stack_supervisor::stack::run_stack(options, stop))
            .map_err(BenchError::StackThread)?
            .join()
            .map_err(|_| BenchError::StackThreadPanicked)?;
        Ok(run?)
    })
}

// ------------------------------------------------------------------------------------------------------------
// The bench
// ------------------------------------------------------------------------------------------------------------

/// What the bench resolved before measuring.
struct Plan {
    duration_ns: u64,
    duration_s: f64,
    scenario: Scenario,
    bin_dir: PathBuf,
    out_dir: PathBuf,
    /// The stack's core (the plant's), where the floor and the ping-pong's initiator run.
    home_core: usize,
    /// Another usable core for the ping-pong's peer (the home core when it is the only one).
    peer_core: usize,
    /// Interleaved slices of the floor threads and the stack.
    rounds: u32,
}

/// How cyclictest went.
enum CyclictestOutcome {
    NotInstalled,
    Failed { version: Option<String>, command: String, error: cyclictest::CyclictestError },
    Ran { version: Option<String>, run: cyclictest::CyclictestRun },
}

/// Everything the measurements produced.
struct Measured {
    /// `bench.hlog`'s histograms: floor thread, cyclictest, both ping-pongs.
    log: IntervalLog,
    floor_spec: floor::FloorSpec,
    floor: floor::FloorRun,
    cyclictest: CyclictestOutcome,
    event_spec: PingPongSpec,
    event: Result<PingPongRun, PingPongError>,
    busy_spec: PingPongSpec,
    busy: Result<PingPongRun, PingPongError>,
    stack: Result<StackRun, BenchError>,
    variants: Option<Vec<variants::VariantRow>>,
    /// What else the machine did during each measurement.
    contention: Vec<(&'static str, Option<Contention>)>,
}

/// Measures what the rest of the machine did (other processes' CPU, steal) while a measurement ran.
pub(crate) struct Meter {
    start: Option<CpuTimes>,
    started: std::time::Instant,
}

impl Meter {
    pub fn start() -> Meter {
        Meter { start: cpu_times(), started: std::time::Instant::now() }
    }

    /// `None` when /proc/stat is not readable.
    pub fn stop(self) -> Option<Contention> {
        let end = cpu_times()?;
        Some(Contention::between(&self.start?, &end, self.started.elapsed().as_secs_f64()))
    }
}

/// `supervisor bench`.
pub fn bench_command(args: &BenchArgs) -> Result<(), BenchError> {
    if let Some(soak) = &args.soak {
        let options = stack_faults::soak::SoakOptions {
            duration_s: stack_faults::soak::parse_soak_duration(soak)?,
            scenario: args.scenario.as_ref().map_or("panda".into(), |p| p.display().to_string()),
            out_dir: output_dir(args.out.as_deref(), "soak")?,
            every_s: 5.0,
            run_args: args.soak_run_args.clone(),
        };
        return if stack_faults::soak::soak(&options)? { Ok(()) } else { Err(BenchError::SoakFailed) };
    }
    if !(args.duration.is_finite() && (1.0..=3600.0).contains(&args.duration)) {
        return Err(BenchError::Duration(args.duration));
    }
    if let Some(rates) = &args.rates {
        let scenario = ScenarioChoice { scenario: args.scenario.clone(), ..Default::default() }.load()?;
        let options = crate::rates::RatesOptions {
            scenario_toml: scenario.to_toml(),
            rates_hz: if rates.is_empty() { crate::rates::DEFAULT_RATES.to_vec() } else { rates.clone() },
            duration_s: args.duration,
            out_dir: output_dir(args.out.as_deref(), "rates")?,
        };
        println!("{}", crate::rates::header());
        crate::rates::rates(&options)?;
        return Ok(());
    }
    if args.duration / f64::from(args.rounds) < 1.0 {
        return Err(BenchError::SliceTooShort { rounds: args.rounds, duration: args.duration });
    }
    let scenario =
        ScenarioChoice { scenario: args.scenario.clone(), duration: Some(args.duration), ..Default::default() }
            .load()?;
    let bin_dir = match &args.bin_dir {
        Some(dir) => dir.clone(),
        None => stack_supervisor::stack::default_bin_dir()?,
    };
    if !bin_dir.join("plant-proc").exists() {
        return Err(BenchError::NoChildren { dir: bin_dir });
    }
    let out_dir = output_dir(args.out.as_deref(), "bench")?;
    let out_dir =
        std::fs::canonicalize(&out_dir).map_err(|source| BenchError::Canonicalize { path: out_dir.clone(), source })?;
    let stop = stack_rt::install_stop_handler()?;
    let launcher = PeerLauncher::this_executable()?;
    let machine = Machine::read();
    let home_core = scenario.stack().cpu_plant;
    let peer_core = machine.usable_cores.iter().copied().find(|&c| c != home_core).unwrap_or(home_core);
    let plan = Plan {
        duration_ns: (args.duration * 1e9).round() as u64,
        duration_s: args.duration,
        scenario,
        bin_dir,
        out_dir,
        home_core,
        peer_core,
        rounds: args.rounds,
    };

    let started_utc = utc_now_text();
    let load_start = load_average();
    let n_variants = if args.variants {
        variants::floor_variants(
            plan.scenario.stack().plant_pre_wake_us * NS_PER_US,
            plan.scenario.stack().keep_core_awake,
        )
        .len()
            + variants::stack_variants(&plan.scenario.stack(), &machine.usable_cores).0.len()
    } else {
        0
    };
    // floor, floor with the plant's pre-wake (when the scenario has one), cyclictest, two ping-pongs, the stack.
    let n_main = if plan.scenario.stack().plant_pre_wake_us > 0 { 6 } else { 5 };
    let n_measurements = n_main + n_variants;
    println!(
        "supervisor bench: {n_measurements} measurements of {} s (about {:.0} s in all), started {started_utc}, load average {}",
        plan.duration_s,
        n_measurements as f64 * (plan.duration_s + 1.5),
        load_average_text(load_start)
    );
    println!(
        "machine: {} cores (usable {:?}), kernel {} {}, {}",
        machine.nproc,
        machine.usable_cores,
        machine.kernel.as_deref().unwrap_or("?"),
        machine.kernel_version.as_deref().unwrap_or(""),
        machine.cpu_model.as_deref().unwrap_or("unknown CPU"),
    );
    let mut notes: Vec<String> = Vec::new();
    if load_start.is_some_and(|[one, _, _]| one > 0.5) {
        notes.push(format!(
            "the load average was {} at the start: the machine was not quiet, the figures may be perturbed",
            load_average_text(load_start)
        ));
    }
    let mut measured = measure(&plan, &machine, &launcher, &stop, &mut notes)?;
    if args.variants {
        settle();
        let ctx = variants::VariantContext {
            scenario: &plan.scenario,
            usable_cores: &machine.usable_cores,
            duration_ns: plan.duration_ns,
            out_dir: &plan.out_dir,
            bin_dir: &plan.bin_dir,
            stop: &stop,
        };
        measured.variants = Some(variants::run_variants(&ctx, &mut notes)?);
    }
    let context = report::Context {
        plan: &plan,
        machine: &machine,
        started_utc,
        finished_utc: utc_now_text(),
        load_start,
        load_end: load_average(),
    };
    Ok(report::report(&context, &measured, &mut notes)?)
}

/// The event ping-pong at the stack's priority, 1 kHz, its grid placed against the kernel's tick with the
/// scenario's `[stack]` deadlines, as the stack places its own at 1 kHz: the two meet the tick alike.
fn event_pingpong_spec(stack: &StackSettings, duration_ns: u64, home_core: usize, peer_core: usize) -> PingPongSpec {
    let rt_end = |core| RtRequest {
        core: Some(core),
        fifo_priority: Some(stack.realtime_priority),
        lock_memory: stack.lock_memory,
    };
    PingPongSpec {
        mode: PingPongMode::Event,
        until: Until::Duration(duration_ns),
        period_ns: PERIOD_NS,
        initiator: rt_end(home_core),
        peers: vec![rt_end(peer_core)],
        warmup: pingpong::WARMUP_ROUND_TRIPS,
        placement: Some(stack.grid_placement(PERIOD_NS)),
    }
}

/// The measurements, one after another: floor thread, cyclictest, event ping-pong, busy-poll ping-pong, stack.
fn measure(
    plan: &Plan,
    machine: &Machine,
    launcher: &PeerLauncher,
    stop: &StopSignal,
    notes: &mut Vec<String>,
) -> Result<Measured, BenchError> {
    let mut log = IntervalLog::create(&plan.out_dir.join("bench.hlog"), BENCH_HISTOGRAMS)?;
    let mut contention = Vec::new();
    let interleaved = measure_interleaved(plan, stop, &mut log, notes)?;
    contention.push(("floor, pre-wake floor and stack (interleaved)", Some(interleaved.contention)));
    let cyclictest = measure_cyclictest(plan, machine, stop, &mut log, notes, &mut contention)?;
    if plan.peer_core == plan.home_core {
        notes.push(format!("one usable core: both ends of the ping-pongs run on core {}", plan.home_core));
    }
    let (event_spec, event) = measure_event_pingpong(plan, launcher, stop, &mut log, notes, &mut contention)?;
    let (busy_spec, busy) = measure_busy_pingpong(plan, launcher, stop, &mut log, &mut contention)?;
    log.finish()?;
    check_stop(stop)?;
    settle();
    Ok(Measured {
        log,
        floor_spec: interleaved.floor_spec,
        floor: interleaved.floor,
        cyclictest,
        event_spec,
        event,
        busy_spec,
        busy,
        stack: interleaved.stack,
        variants: None,
        contention,
    })
}

/// The histogram `name` of `bench.hlog`.
fn histogram(log: &IntervalLog, name: &str) -> Result<HistId, BenchError> {
    log.set.id(name).ok_or_else(|| BenchError::MissingHistogram(name.into()))
}

/// The cores kept out of idle while a measurement runs, as the stack keeps them (none if it does not).
fn keep_awake(stack: &StackSettings, cores: &[usize]) -> (CoreKeeper, Vec<stack_rt::RtSetupError>) {
    CoreKeeper::start(if stack.keep_core_awake { cores } else { &[] })
}

/// What the interleaved rounds measured.
struct Interleaved {
    floor_spec: floor::FloorSpec,
    /// Every round's floor thread, in one run.
    floor: floor::FloorRun,
    /// Every round's stack run, in one record.
    stack: Result<StackRun, BenchError>,
    /// What else the machine did during the rounds.
    contention: Contention,
}

/// 1. The floor thread, the same thread with the plant's pre-wake spin, and the stack, in `rounds` interleaved
///    slices (ABAB...): the VM's noise drifts over minutes, and the targets compare these three.
fn measure_interleaved(
    plan: &Plan,
    stop: &StopSignal,
    log: &mut IntervalLog,
    notes: &mut Vec<String>,
) -> Result<Interleaved, BenchError> {
    let stack = plan.scenario.stack();
    let rounds = plan.rounds.max(1);
    let floor_spec = floor::FloorSpec {
        core: Some(plan.home_core),
        fifo_priority: Some(stack.realtime_priority),
        lock_memory: stack.lock_memory,
        zero_dma_latency: stack.zero_dma_latency,
        keep_awake: stack.keep_core_awake,
        duration_ns: plan.duration_ns / u64::from(rounds),
        period_ns: PERIOD_NS,
        pre_wake_ns: None,
    };
    let mut floor_run: Option<floor::FloorRun> = None;
    let mut stack_run: Option<Result<StackRun, BenchError>> = None;
    let mut contention = Contention::default();
    for round in 1..=rounds {
        let meter = Meter::start();
        let run = measure_floor_round(plan, &floor_spec, round, stop, log)?;
        match floor_run.as_mut() {
            Some(all) => all.absorb(run),
            None => floor_run = Some(run),
        }
        let run = measure_stack_round(plan, round, stop, notes)?;
        stack_run = Some(match (stack_run.take(), run) {
            (None, run) => run,
            (Some(Ok(mut all)), Ok(run)) => {
                all.absorb(run);
                Ok(all)
            }
            (Some(Err(e)), _) | (_, Err(e)) => Err(e),
        });
        if let Some(c) = meter.stop() {
            contention.add(&c);
        }
        check_stop(stop)?;
        settle();
    }
    let floor_run = floor_run.ok_or(BenchError::NoFloorRound)?;
    let stack_run = stack_run.ok_or(BenchError::NoStackRound)?;
    notes.extend(floor_run.rt.denials().map(|d| format!("floor thread: {d}")));
    notes.extend(floor_run.dma_latency_error.iter().map(|e| format!("floor thread: {e}")));
    notes.extend(floor_run.keeper_error.iter().map(|e| format!("floor thread: {e}")));
    Ok(Interleaved { floor_spec, floor: floor_run, stack: stack_run, contention })
}

/// One round's floor thread, then the same thread with the plant's pre-wake spin (when the scenario has one),
/// each logged; returns the plain floor thread's run.
fn measure_floor_round(
    plan: &Plan,
    floor_spec: &floor::FloorSpec,
    round: u32,
    stop: &StopSignal,
    log: &mut IntervalLog,
) -> Result<floor::FloorRun, BenchError> {
    let stack = plan.scenario.stack();
    let (rounds, slice_s) = (plan.rounds.max(1), plan.duration_s / f64::from(plan.rounds.max(1)));
    eprintln!(
        "bench: [1/4] round {round}/{rounds}: floor (thread), {slice_s} s on a 1 kHz grid, SCHED_FIFO {}, core {}",
        stack.realtime_priority, plan.home_core
    );
    let phase_start = monotonic_ns();
    let run = floor::measure_floor(floor_spec, stop)?;
    log.record_phase(histogram(log, FLOOR_THREAD)?, phase_start, &run.samples);
    check_stop(stop)?;
    settle();
    let pre_wake_ns = stack.plant_pre_wake_us * NS_PER_US;
    if pre_wake_ns > 0 {
        eprintln!(
            "bench: [1/4] round {round}/{rounds}: floor (thread, pre-wake spin {} us), {slice_s} s, as the plant wakes",
            stack.plant_pre_wake_us
        );
        let phase_start = monotonic_ns();
        let spec = floor::FloorSpec { pre_wake_ns: Some(pre_wake_ns), ..*floor_spec };
        let pre_wake = floor::measure_floor(&spec, stop)?;
        log.record_phase(histogram(log, FLOOR_PRE_WAKE)?, phase_start, &pre_wake.samples);
        check_stop(stop)?;
        settle();
    }
    Ok(run)
}

/// One round's stack run, with the usual outputs of `supervisor run` in stack/ (stack/round-N/ for several
/// rounds). The outer error ends the bench (no slice of the scenario); the inner one is the round's.
fn measure_stack_round(
    plan: &Plan,
    round: u32,
    stop: &StopSignal,
    notes: &mut Vec<String>,
) -> Result<Result<StackRun, BenchError>, BenchError> {
    let (rounds, slice_s) = (plan.rounds.max(1), plan.duration_s / f64::from(plan.rounds.max(1)));
    eprintln!(
        "bench: [1/4] round {round}/{rounds}: the stack, realtime mode, {} scenario, {slice_s} s",
        plan.scenario.preset_name()
    );
    let stack_dir = if rounds == 1 {
        plan.out_dir.join("stack")
    } else {
        plan.out_dir.join("stack").join(format!("round-{round}"))
    };
    let scenario = plan.scenario.with_duration(slice_s).map_err(|source| BenchError::Slice { slice_s, source })?;
    Ok(stack_options(&scenario, &stack_dir, &plan.bin_dir, true, true).and_then(|options| {
        let run = run_stack_thread(&options, stop)?;
        if let Err(e) = stack_analysis::run_report::write_stack_outputs(&options, &run) {
            notes.push(format!("stack outputs in {}: {e}", stack_dir.display()));
        }
        Ok(run)
    }))
}

/// 1b. cyclictest, when installed, its cores kept out of idle as the stack keeps its own.
fn measure_cyclictest(
    plan: &Plan,
    machine: &Machine,
    stop: &StopSignal,
    log: &mut IntervalLog,
    notes: &mut Vec<String>,
    contention: &mut Vec<(&'static str, Option<Contention>)>,
) -> Result<CyclictestOutcome, BenchError> {
    let stack = plan.scenario.stack();
    let home_core = plan.home_core;
    let Some(path) = cyclictest::find() else {
        eprintln!("bench: [2/4] floor (cyclictest): not installed (Debian: apt-get install rt-tests); skipped");
        return Ok(CyclictestOutcome::NotInstalled);
    };
    let info = cyclictest::info(&path);
    let spec = cyclictest::CyclictestSpec {
        priority: stack.realtime_priority,
        core: machine.usable_cores.contains(&home_core).then_some(home_core),
        duration_s: plan.duration_s.ceil() as u64,
        range_us: cyclictest::HISTOGRAM_RANGE_US,
        default_system: !stack.zero_dma_latency && info.supports_default_system,
    };
    if !stack.zero_dma_latency && !info.supports_default_system {
        notes.push("cyclictest has no --default-system: it held /dev/cpu_dma_latency at 0, the stack does not".into());
    }
    eprintln!(
        "bench: [2/4] floor (cyclictest {}): cyclictest {}",
        info.version.as_deref().unwrap_or("?"),
        spec.args().join(" ")
    );
    let meter = Meter::start();
    let phase_start = monotonic_ns();
    let (keeper, keeper_errors) = keep_awake(&stack, &[home_core]);
    let result = cyclictest::run(&path, &spec, stop);
    drop(keeper);
    notes.extend(keeper_errors.iter().map(|e| format!("cyclictest: {e}")));
    contention.push(("floor (cyclictest)", meter.stop()));
    let outcome = match result {
        Ok(run) => {
            // Its own warning about the flag the bench passed is no news.
            let expected = |l: &str| spec.default_system && l.contains("not setting cpu_dma_latency");
            notes.extend(
                run.stderr
                    .lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !expected(l))
                    .map(|l| format!("cyclictest: {l}")),
            );
            // cyclictest's samples carry no time: they fill one interval spanning its run.
            let end_ns = monotonic_ns();
            let ct_id = histogram(log, FLOOR_CYCLICTEST)?;
            log.close_at(phase_start);
            for value in run.histogram.iter_recorded() {
                for _ in 0..value.count_at_value() {
                    log.set.record(ct_id, value.value_iterated_to());
                }
            }
            log.close_at(end_ns);
            CyclictestOutcome::Ran { version: info.version, run }
        }
        Err(error) => CyclictestOutcome::Failed {
            version: info.version,
            command: format!("{} {}", path.display(), spec.args().join(" ")),
            error,
        },
    };
    check_stop(stop)?;
    settle();
    Ok(outcome)
}

/// 2a. The event ping-pong at the stack's priority, its cores kept out of idle as the stack keeps its own; kept
///     during the run, logged after it.
fn measure_event_pingpong(
    plan: &Plan,
    launcher: &PeerLauncher,
    stop: &StopSignal,
    log: &mut IntervalLog,
    notes: &mut Vec<String>,
    contention: &mut Vec<(&'static str, Option<Contention>)>,
) -> Result<(PingPongSpec, Result<PingPongRun, PingPongError>), BenchError> {
    let stack = plan.scenario.stack();
    let (home_core, peer_core) = (plan.home_core, plan.peer_core);
    let event_spec = event_pingpong_spec(&stack, plan.duration_ns, home_core, peer_core);
    eprintln!(
        "bench: [3/4] iceoryx2 event ping-pong: {} s at 1 kHz, SCHED_FIFO {}, cores {home_core} <-> {peer_core}",
        plan.duration_s, stack.realtime_priority
    );
    let mut event_samples: Vec<(u64, u64)> = Vec::with_capacity((plan.duration_ns / PERIOD_NS + 16) as usize);
    let meter = Meter::start();
    let phase_start = monotonic_ns();
    let (keeper, keeper_errors) = keep_awake(&stack, &[home_core]);
    notes.extend(keeper_errors.iter().map(|e| format!("event ping-pong: {e}")));
    let event_run = {
        let mut sink = |trip: RoundTrip| {
            if event_samples.len() < event_samples.capacity() {
                event_samples.push((trip.sent_ns, trip.round_trip_ns));
            }
        };
        run_pingpong(&event_spec, launcher, stop, &mut sink)
    };
    drop(keeper);
    contention.push(("iceoryx2 event ping-pong", meter.stop()));
    log.record_phase(histogram(log, EVENT_ROUND_TRIP)?, phase_start, &event_samples);
    check_stop(stop)?;
    settle();
    Ok((event_spec, event_run))
}

/// 2b. The busy-poll ping-pong at SCHED_OTHER, logged as it runs (millions of round trips).
fn measure_busy_pingpong(
    plan: &Plan,
    launcher: &PeerLauncher,
    stop: &StopSignal,
    log: &mut IntervalLog,
    contention: &mut Vec<(&'static str, Option<Contention>)>,
) -> Result<(PingPongSpec, Result<PingPongRun, PingPongError>), BenchError> {
    let (home_core, peer_core) = (plan.home_core, plan.peer_core);
    let other_end = |core| RtRequest { core: Some(core), fifo_priority: None, lock_memory: false };
    let busy_spec = PingPongSpec {
        mode: PingPongMode::BusyPoll,
        until: Until::Duration(plan.duration_ns),
        period_ns: PERIOD_NS,
        initiator: other_end(home_core),
        peers: vec![other_end(peer_core)],
        warmup: pingpong::WARMUP_ROUND_TRIPS,
        placement: None,
    };
    eprintln!(
        "bench: [4/4] iceoryx2 busy-poll ping-pong: {} s back to back, SCHED_OTHER, cores {home_core} <-> {peer_core}",
        plan.duration_s
    );
    log.close_at(monotonic_ns());
    let meter = Meter::start();
    let busy_run = {
        let busy_id = histogram(log, BUSY_POLL_ROUND_TRIP)?;
        let mut sink = |trip: RoundTrip| log.record(busy_id, trip.sent_ns, trip.round_trip_ns);
        run_pingpong(&busy_spec, launcher, stop, &mut sink)
    };
    contention.push(("iceoryx2 busy-poll ping-pong", meter.stop()));
    log.close_at(monotonic_ns());
    Ok((busy_spec, busy_run))
}

fn check_stop(stop: &StopSignal) -> Result<(), BenchError> {
    if stop.is_stop_requested() {
        Err(BenchError::Stopped)
    } else {
        Ok(())
    }
}

fn empty_histogram() -> Histogram<u64> {
    Histogram::new_with_bounds(
        latency::LOWEST_DISCERNIBLE_NS,
        latency::HIGHEST_TRACKABLE_NS,
        latency::SIGNIFICANT_DIGITS,
    )
    .expect("the latency set's bounds are valid")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_event_ping_pong_places_its_grid_as_the_stack_at_1_khz() {
        let stack = StackSettings::default();
        let spec = event_pingpong_spec(&stack, 5 * NS_PER_MS, 1, 0);
        assert_eq!(spec.placement, Some(stack.grid_placement(NS_PER_MS)));
        // The default stack's whole milliseconds fall 725 us after each tick: a tick at 275 us past one.
        let first = spec.placement.expect("placed").first_tick_ns(7 * NS_PER_MS);
        assert_eq!(first % NS_PER_MS, 275 * stack_rt::NS_PER_US, "first tick {first}");
    }

    #[test]
    fn the_interval_log_closes_every_second_and_at_phase_boundaries() {
        let dir = std::env::temp_dir().join(format!("bench-log-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("temp dir");
        let path = dir.join("bench.hlog");
        let mut log = IntervalLog::create(&path, BENCH_HISTOGRAMS).expect("log");
        let id = log.set.id(FLOOR_THREAD).expect("id");
        let t0 = log.interval_start_ns;
        for k in 0..2_500u64 {
            log.record(id, t0 + k * NS_PER_MS, 1_000 + k);
        }
        log.close_at(t0 + 2_600 * NS_PER_MS);
        log.finish().expect("written");
        let text = std::fs::read_to_string(&path).expect("read");
        // Intervals closed at 1 s, 2 s and 2.6 s (the end comes sooner in real time), each with every histogram.
        let interval_lines = text.lines().filter(|l| l.starts_with("Tag=")).count();
        assert_eq!(interval_lines, 3 * BENCH_HISTOGRAMS.len(), "{text}");
        assert_eq!(log.set.total(id).map(Histogram::len), Some(2_500));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
