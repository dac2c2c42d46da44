use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use junction::scenario::IdmParams;
use junction::scenario::{builtin, builtin_names, Scenario, ShieldMode};
use junction::server::admit::Admission;
use junction::shield::certificate::certificate;
use junction::study::calibrate::calibrate;
use junction::study::car_following::{read_trajectory, replay, ReplayParams};
use junction::study::play::{simulate, Policy, PolicyKind};
use std::process::ExitCode;

fn progress(n: u64, what: &str) -> Result<indicatif::ProgressBar> {
    let style = indicatif::ProgressStyle::with_template(&format!(
        "{{bar:40}} {{pos}}/{{len}} {what} {{per_sec}} eta {{eta}}"
    ))
    .context("progress template")?;
    Ok(indicatif::ProgressBar::new(n).with_style(style))
}

/// `println!` that returns the write's error instead of panicking on it: when the reader of a
/// pipe has gone (`junction scenarios | head -1`) the command ends quietly ([`main`]).
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*)
    }};
}

/// `print!` as [`outln!`] is `println!`.
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout().lock(), $($arg)*)
    }};
}

mod audit;
mod bench;
mod render;

/// Whether an error is a write to a pipe whose reader has gone.
fn broken_pipe(e: &anyhow::Error) -> bool {
    e.chain().any(|c| {
        c.downcast_ref::<std::io::Error>().is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe)
    })
}

#[derive(Parser)]
#[command(
    name = "junction",
    version,
    about = "Intersection traffic simulator with a prediction shield for safe RL"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the built-in scenarios, one a line (name, then description); --show prints one as TOML.
    Scenarios {
        #[arg(long, value_name = "NAME")]
        show: Option<String>,
    },
    /// Run whole episodes with a built-in policy and print the episode summary.
    Simulate {
        /// Built-in scenario name or path to a TOML file.
        #[arg(long, default_value = "t-junction-left")]
        scenario: String,
        /// Episodes to run (seeds seed, seed + 1, …).
        #[arg(long, default_value_t = 100)]
        episodes: u64,
        #[arg(long, value_enum, default_value = "random")]
        policy: PolicyKind,
        /// Acceleration of go-when-safe's go, m/s² (one of the scenario's go_accels).
        #[arg(long, default_value_t = 1.5)]
        go_accel: f64,
        /// Override traffic.density (vehicles per second per lane).
        #[arg(long)]
        density: Option<f64>,
        /// What the env does with the shield's verdict (shield.mode): mask (the paper's),
        /// replace (offer everything, carry out an unsafe go as wait) or off.
        #[arg(long, value_enum)]
        shield_mode: Option<ShieldMode>,
        /// The shield off: the same as --shield-mode off.
        #[arg(long, conflicts_with = "shield_mode")]
        no_shield: bool,
        /// Extra traffic margin, m (overrides shield.extra_margin).
        #[arg(long)]
        margin: Option<f64>,
        /// Override any scenario field: --set traffic.imperfection=0 (repeatable).
        #[arg(long = "set", value_name = "KEY=VALUE", value_parser = junction::scenario::parse_override)]
        set: Vec<(String, toml::Value)>,
        /// First episode seed; episode i uses seed + i.
        /// The same episodes as `reset(seed = seed + i)` through the server; an env that the server
        /// resets itself (autoreset) follows `episode_seed` instead (docs/architecture.md, Seeds).
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print the summary as one JSON object on the last line.
        #[arg(long)]
        json: bool,
        /// Save every episode as a recording in this folder (episode-SEED.json, for
        /// `junction replay`; docs/recording.md).
        #[arg(long, value_name = "DIR")]
        record: Option<std::path::PathBuf>,
    },
    /// Draw an episode with a built-in policy: a PNG of one frame or an animated GIF.
    Render(render::RenderArgs),
    /// Re-run a recorded episode and check that every step is bit-identical (exit status 1 if
    /// not); optionally draw it to a GIF.
    Replay(render::ReplayArgs),
    /// Replay a recorded leader and compare our IDM follower with the recorded follower.
    ValidateCarFollowing {
        /// CSV with columns t, leader_pos, leader_speed, follower_pos, follower_speed[, brakelight].
        #[arg(long)]
        trajectory: std::path::PathBuf,
        /// Largest allowed absolute error in position (m) and speed (m/s).
        #[arg(long, default_value_t = 1e-6)]
        tolerance: f64,
        /// The follower's desired speed (lane limit × speed factor), m/s.
        #[arg(long, default_value_t = 13.4)]
        v0: f64,
        /// Length of the recorded leader, m.
        #[arg(long, default_value_t = 5.0)]
        leader_length: f64,
        /// IDM maximum acceleration a, m/s² (SUMO default).
        #[arg(long, default_value_t = 2.6)]
        accel: f64,
        /// IDM comfortable deceleration b, m/s².
        #[arg(long, default_value_t = 4.5)]
        decel: f64,
        /// Hardest braking, m/s².
        #[arg(long, default_value_t = 9.0)]
        emergency_decel: f64,
        /// Desired time headway, s.
        #[arg(long, default_value_t = 1.0)]
        tau: f64,
        /// Standstill gap, m.
        #[arg(long, default_value_t = 2.5)]
        min_gap: f64,
        /// Acceleration exponent.
        #[arg(long, default_value_t = 4.0)]
        delta: f64,
        /// SUMO idmStepping, s.
        #[arg(long, default_value_t = 0.25)]
        stepping: f64,
        /// Print one JSON object on the last line.
        #[arg(long)]
        json: bool,
    },
    /// Fit the shield's quadratic prediction uncertainty from simulated traffic; prints TOML.
    Calibrate {
        #[arg(long, default_value = "t-junction-left")]
        scenario: String,
        /// Episodes of traffic to record.
        #[arg(long, default_value_t = 200)]
        episodes: u32,
        /// Steps recorded per episode after warm-up.
        #[arg(long, default_value_t = 300)]
        steps: u32,
        /// Longest prediction horizon, steps (default: what the slowest go needs).
        #[arg(long)]
        horizon: Option<u32>,
        /// Seed of the first episode.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Print the per-horizon errors and the fit as JSON instead of TOML.
        #[arg(long)]
        json: bool,
    },
    /// The paper's safety certificate: κ_n and the union-bound δ, from given σs or (--measure)
    /// from σ_M, σ_c, σ_n, α_c and κ_c measured on the scenario's simulated traffic.
    Certificate {
        /// Measure the inputs from simulated trajectories of --scenario instead.
        #[arg(long)]
        measure: bool,
        /// With --measure: built-in scenario name or path to a TOML file.
        #[arg(long, default_value = "t-junction-left")]
        scenario: String,
        /// With --measure: episodes of traffic to record (each run twice: with and without noise).
        #[arg(long, default_value_t = 200)]
        episodes: u32,
        /// With --measure: steps recorded per episode after warm-up.
        #[arg(long, default_value_t = 300)]
        steps: u32,
        /// With --measure: seed of the first episode.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Measured standard deviation of the trajectory, σ_M.
        #[arg(long, required_unless_present = "measure")]
        sigma_m: Option<f64>,
        /// Its control part, σ_c (σ_c² + σ_n² = σ_M²).
        #[arg(long, required_unless_present = "measure")]
        sigma_c: Option<f64>,
        /// Its noise part, σ_n.
        #[arg(long, required_unless_present = "measure")]
        sigma_n: Option<f64>,
        /// Margin in measured standard deviations σ_M.
        #[arg(long, required_unless_present = "measure")]
        k: Option<f64>,
        /// How far traffic controls away, in σ_c.
        #[arg(long, required_unless_present = "measure")]
        kappa_c: Option<f64>,
        /// Agents in the union bound.
        #[arg(long, default_value_t = 1)]
        agents: u32,
        /// Print one JSON object on the last line.
        #[arg(long)]
        json: bool,
    },
    /// Audit the shield at scale: collisions and envelope exits against the stated δ.
    Audit(audit::AuditArgs),
    /// Measure steps per second in-process.
    Bench(bench::BenchArgs),
    /// A bare ZeroMQ + MessagePack echo (the transport's floor, for benchmarks): replies to
    /// {cmd: "echo", size: N} with N bytes.
    Echo {
        #[arg(long, default_value = "tcp://127.0.0.1:5556")]
        endpoint: String,
    },
    /// Serve envs over ZeroMQ + MessagePack (docs/protocol.md).
    Serve {
        /// ZeroMQ endpoint to bind (tcp://HOST:PORT or ipc://PATH).
        #[arg(long, default_value = "tcp://127.0.0.1:5555")]
        endpoint: String,
        /// Threads stepping a handle's envs, the server's own included (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// Largest request accepted, bytes.
        #[arg(long, default_value_t = 64 << 20)]
        max_message_bytes: u64,
        /// Most envs one `make` may ask for.
        #[arg(long, default_value_t = 4096)]
        max_envs_per_handle: u32,
        /// Most envs alive on the server, over all clients.
        #[arg(long, default_value_t = 100_000)]
        max_envs: u32,
        /// Most handles one client may hold at once (a client: a CURVE key or authenticated
        /// user over all its connections, else one connection).
        #[arg(long, default_value_t = 256)]
        max_handles_per_client: u32,
        /// Most envs one client may hold over all its handles.
        #[arg(long, default_value_t = 16_384)]
        max_envs_per_client: u32,
        /// Envs kept for newcomers: a make that takes a client beyond its first this many envs
        /// must leave this many of --max-envs free.
        #[arg(long, default_value_t = 64)]
        reserved_envs: u32,
        /// Most world steps one request may cost (envs x an episode start's steps); dearer
        /// requests are refused with limit_exceeded before any work.
        #[arg(long, default_value_t = 16_000_000)]
        max_request_cost: u64,
        /// Most work units one request may spend as it runs (vehicle updates, sensor updates,
        /// shield checks), shared equally by its envs; an env whose share runs out is stopped
        /// and must be reset (limit_exceeded).
        #[arg(long, default_value_t = junction_protocol::DEFAULT_MAX_REQUEST_WORK)]
        max_request_work: u64,
        /// Admission of scenarios (make, reset options), checked before anything is built:
        /// most road.arm_length x sensing.range, m².
        #[arg(long, default_value_t = Admission::default().max_road_sensing)]
        max_road_sensing: f64,
        /// Most observation.bins.
        #[arg(long, default_value_t = Admission::default().max_bins)]
        max_bins: u32,
        /// Most egos of one scenario.
        #[arg(long, default_value_t = Admission::default().max_egos)]
        max_egos: u32,
        /// Most go-profile steps: egos x go profiles x shield.horizon_steps.
        #[arg(long, default_value_t = Admission::default().max_plan_steps)]
        max_plan_steps: u64,
        /// Least time.dt, s.
        #[arg(long, default_value_t = Admission::default().min_dt)]
        min_dt: f64,
        /// Most IDM sub-steps per world step (time.dt / traffic.idm.stepping).
        #[arg(long, default_value_t = Admission::default().max_idm_sub_steps)]
        max_idm_sub_steps: u64,
        /// Most world steps of time.warmup.
        #[arg(long, default_value_t = Admission::default().max_warmup_steps)]
        max_warmup_steps: u64,
        /// Most bytes one env (and what a handle's envs share) may take, computed before it is built.
        #[arg(long, default_value_t = Admission::default().max_env_bytes)]
        max_env_bytes: u64,
        /// Most bytes of one step reply's blocks, computed at make.
        #[arg(long, default_value_t = Admission::default().max_reply_bytes)]
        max_reply_bytes: u64,
        /// Largest render frame, width x height pixels.
        #[arg(long, default_value_t = 2048 * 2048)]
        max_render_pixels: u64,
        /// Messages each peer may have queued each way; a reply that does not fit is dropped.
        #[arg(long, default_value_t = 16)]
        peer_queue: u32,
        /// Seconds a reply may wait for room in a peer's full queue before the peer counts as
        /// not reading (its handles are freed, its replies dropped); others never wait for it.
        #[arg(long, default_value_t = 5.0)]
        send_timeout: f64,
        /// Seconds between ZMTP heartbeats; a peer silent for three is disconnected.
        #[arg(long, default_value_t = 2.0)]
        heartbeat: f64,
        /// error, warn, info, debug or trace (or a tracing filter).
        #[arg(long, default_value = "info")]
        log_level: String,
        /// Allow an endpoint that is not loopback (tcp://0.0.0.0:…, a LAN address). Read
        /// docs/security.md first: traffic is not encrypted.
        #[arg(long)]
        allow_remote: bool,
        /// Require this shared secret of every client (also JUNCTION_TOKEN): its PLAIN password,
        /// checked in the handshake before any request is read (in `hello` with CURVE).
        #[arg(long, env = "JUNCTION_TOKEN", hide_env_values = true)]
        token: Option<String>,
        /// Most connections served at once; a new one's first request beyond is refused with
        /// limit_exceeded and the connection closed.
        #[arg(long, default_value_t = junction::server::gate::ConnectionLimits::default().max_connections)]
        max_connections: u32,
        /// Most connections accepted that have sent no request yet (unfinished handshakes
        /// included); beyond, the oldest is closed.
        #[arg(long, default_value_t = junction::server::gate::ConnectionLimits::default().max_pending)]
        max_pending: u32,
        /// Free the handles of clients that send nothing for this many seconds (0 = never).
        #[arg(long, default_value_t = 3600.0)]
        idle_timeout: f64,
        /// CURVE: this server's secret certificate (a .key_secret file from `junction keygen`);
        /// connections are then encrypted and must authenticate (docs/security.md).
        #[arg(long, requires = "curve_authorized")]
        curve_secret: Option<std::path::PathBuf>,
        /// CURVE: a directory of the client public keys (.key files) to accept.
        #[arg(long, requires = "curve_secret")]
        curve_authorized: Option<std::path::PathBuf>,
    },
    /// Write a CURVE key pair: NAME.key (public) and NAME.key_secret (docs/security.md).
    Keygen {
        /// Base path of the two files (neither may exist yet).
        name: std::path::PathBuf,
    },
}

pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    match run(cli.command) {
        Ok(code) => code,
        // The reader stopped reading (`| head`): what it wanted was written.
        Err(e) if broken_pipe(&e) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// Loads a scenario and applies the command line's overrides (dotted key, value).
fn load(
    scenario: &str,
    overrides: &[(&str, Option<toml::Value>)],
    set: &[(String, toml::Value)],
) -> Result<Scenario> {
    let sc = Scenario::load(scenario)?;
    let mut o = toml::Table::new();
    for (k, v) in set {
        o.insert(k.clone(), v.clone());
    }
    for (k, v) in overrides {
        if let Some(v) = v {
            o.insert(k.to_string(), v.clone());
        }
    }
    Ok(if o.is_empty() { sc } else { sc.with_overrides(o)? })
}

/// [`simulate`], saving each episode as a recording `DIR/episode-SEED.json`.
fn simulate_recorded(
    scenario: Scenario,
    policy: &Policy,
    episodes: u64,
    seed: u64,
    dir: &std::path::Path,
    mut each: impl FnMut(),
) -> Result<junction::study::play::Summary> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let mut env = junction::env::Env::new(scenario.clone())?;
    let mut summary = junction::study::play::Summary::default();
    let mut steps = 0;
    let t0 = std::time::Instant::now();
    for i in 0..episodes {
        let s = seed.wrapping_add(i);
        let mut rec = junction::recording::Recorder::new(&scenario, s)?;
        let mut trials = Vec::new();
        let mut counts = std::mem::take(&mut summary);
        steps += junction::study::play::play_episode_counted(
            &mut env,
            policy,
            s,
            |m| trials.push(*m),
            |e, m| rec.observe(e, m),
            |e, a| junction::study::play::count_decisions(&mut counts, e, a),
        )?;
        summary = counts;
        for m in &trials {
            summary.add(m);
        }
        rec.finish().save(&dir.join(format!("episode-{s}.json")))?;
        each();
    }
    summary.finish(steps, t0.elapsed().as_secs_f64());
    Ok(summary)
}

/// The measured certificate as a few readable lines.
fn measured_text(m: &junction::study::measure::Measured) -> String {
    let mut s = format!(
        "{}: {} samples from {} episodes × {} steps; mean tracked vehicles (the union bound's m) {:.2}\n\
         stated in the scenario: alpha_c {}, kappa_c {}\n",
        m.scenario, m.samples, m.episodes, m.steps_per_episode, m.agents, m.stated_alpha_c, m.stated_kappa_c
    );
    s += "go (m/s²)  t* (s)  margin (m)  sigma_M  sigma_c  sigma_n  alpha_c  kappa_c      k  kappa_n  1/(2kn²)  1/(1+kn²)   delta  delta(Cantelli)  unseen range needed (m)\n";
    for p in &m.profiles {
        s += &format!(
            "{:>9}  {:>6.1}  {:>10.2}  {:>7.3}  {:>7.3}  {:>7.3}  {:>7.3}  {:>7.3}  {:>5.2}  {:>7.2}  {:>8.2e}  {:>9.2e}  {:>6.2e}  {:>15.2e}  {:>23.0}{}\n",
            p.accel,
            p.t,
            p.margin,
            p.sigma_m,
            p.sigma_c,
            p.sigma_n,
            p.alpha_c,
            p.kappa_c,
            p.k,
            p.kappa_n,
            p.chebyshev_half,
            p.cantelli,
            p.delta,
            p.delta_cantelli,
            p.unseen_range_needed,
            if p.steps.is_none() { "  (cannot complete)" } else { "" }
        );
    }
    s += &format!(
        "worst profile: alpha_c {:.3}, kappa_c {:.3}, kappa_n {:.2}, delta {:.3e} (Cantelli {:.3e})\n",
        m.alpha_c, m.kappa_c, m.kappa_n, m.delta, m.delta_cantelli
    );
    s += &m.unseen_speed.text();
    s.push('\n');
    s
}

fn run(cmd: Command) -> Result<ExitCode> {
    match cmd {
        Command::Scenarios { show } => {
            if let Some(name) = show {
                match builtin(&name) {
                    Some(text) => out!("{text}")?,
                    None => bail!(
                        "unknown scenario '{name}' (built-in: {})",
                        builtin_names().collect::<Vec<_>>().join(", ")
                    ),
                }
            } else {
                for name in builtin_names() {
                    let sc = Scenario::load(name)?;
                    outln!("{name}\t{}", sc.description)?;
                }
            }
        }
        Command::Simulate {
            scenario,
            episodes,
            policy,
            go_accel,
            density,
            shield_mode,
            no_shield,
            margin,
            set,
            seed,
            json,
            record,
        } => {
            let mode = if no_shield { Some(ShieldMode::Off) } else { shield_mode };
            let sc = load(
                &scenario,
                &[
                    ("traffic.density", density.map(toml::Value::Float)),
                    ("shield.extra_margin", margin.map(toml::Value::Float)),
                    ("shield.mode", mode.map(|m| toml::Value::String(m.name().into()))),
                    // The random continuous policy plays the continuous variant.
                    (
                        "env.action",
                        (policy == PolicyKind::RandomContinuous)
                            .then(|| toml::Value::String("continuous".into())),
                    ),
                ],
                &set,
            )?;
            let go_action = go_action(&sc, policy, go_accel)?;
            let bar = progress(episodes, "episodes")?;
            let policy = Policy { kind: policy, go_action };
            let summary = match record {
                None => simulate(sc, &policy, episodes, seed, || bar.inc(1))?,
                Some(dir) => simulate_recorded(sc, &policy, episodes, seed, &dir, || bar.inc(1))?,
            };
            bar.finish_and_clear();
            if json {
                outln!("{}", serde_json::to_string(&summary)?)?;
            } else {
                outln!("{}", serde_json::to_string_pretty(&summary)?)?;
            }
        }
        Command::ValidateCarFollowing {
            trajectory,
            tolerance,
            v0,
            leader_length,
            accel,
            decel,
            emergency_decel,
            tau,
            min_gap,
            delta,
            stepping,
            json,
        } => {
            let text = std::fs::read_to_string(&trajectory)
                .with_context(|| format!("cannot read {}", trajectory.display()))?;
            let rows = read_trajectory(&text)?;
            let idm = IdmParams { accel, decel, emergency_decel, tau, min_gap, delta, stepping };
            let sc = Scenario::load("t-junction-left")?;
            let params = ReplayParams { idm, v0, leader_length, brake_light: sc.traffic.brake_light };
            let report = replay(&rows, &params)?;
            let ok = report.max_position_error <= tolerance
                && report.max_speed_error <= tolerance
                && report.brakelight_mismatches.unwrap_or(0) == 0;
            if json {
                outln!(
                    "{}",
                    serde_json::to_string(
                        &serde_json::json!({ "report": report, "tolerance": tolerance, "pass": ok })
                    )?
                )?;
            } else {
                outln!(
                    "{} steps at dt {} s: max |position error| {:.3e} m, max |speed error| {:.3e} m/s, brake-light mismatches {} (tolerance {:e}): {}",
                    report.steps,
                    report.dt,
                    report.max_position_error,
                    report.max_speed_error,
                    report.brakelight_mismatches.map_or("n/a".into(), |m| m.to_string()),
                    tolerance,
                    if ok { "PASS" } else { "FAIL" }
                )?;
            }
            return Ok(if ok { ExitCode::SUCCESS } else { ExitCode::FAILURE });
        }
        Command::Calibrate { scenario, episodes, steps, horizon, seed, json } => {
            let sc = Scenario::load(&scenario)?;
            let horizon = horizon.unwrap_or_else(|| {
                let road = junction::world::road::Road::build(&sc);
                let plan = junction::shield::ShieldPlan::new(&sc, &road);
                plan.plans.iter().flatten().filter_map(|p| p.steps).max().unwrap_or(sc.shield.horizon_steps)
            });
            if horizon == 0 || steps == 0 || episodes == 0 {
                bail!("--episodes, --steps and --horizon must be at least 1");
            }
            eprintln!(
                "calibrating over {episodes} episodes of {steps} steps, horizons up to {horizon} steps"
            );
            let cal = calibrate(&sc, episodes, steps, horizon, seed);
            if json {
                outln!("{}", serde_json::to_string(&cal)?)?;
            } else {
                out!("{}", cal.to_toml(&scenario, seed))?;
            }
        }
        Command::Certificate { measure: true, scenario, episodes, steps, seed, json, .. } => {
            if episodes == 0 || steps == 0 {
                bail!("--episodes and --steps must be at least 1");
            }
            let sc = Scenario::load(&scenario)?;
            for w in sc.warnings() {
                eprintln!("warning: {w}");
            }
            eprintln!("measuring over {episodes} episodes of {steps} steps, with and without noise");
            let m = junction::study::measure::measure(&sc, episodes, steps, seed);
            if json {
                outln!("{}", serde_json::to_string(&m)?)?;
            } else {
                out!("{}", measured_text(&m))?;
            }
        }
        Command::Certificate { sigma_m, sigma_c, sigma_n, k, kappa_c, agents, json, .. } => {
            let need = |v: Option<f64>, name: &str| v.with_context(|| format!("--{name} is required"));
            let c = certificate(
                need(sigma_m, "sigma-m")?,
                need(sigma_c, "sigma-c")?,
                need(sigma_n, "sigma-n")?,
                need(k, "k")?,
                need(kappa_c, "kappa-c")?,
                agents,
            )?;
            if json {
                outln!("{}", serde_json::to_string(&c)?)?;
            } else {
                outln!(
                    "alpha_c {:.4}, alpha_n {:.4}; kappa_n = (k + kappa_c·alpha_c)/alpha_n = {:.4}\n\
                     per agent P[leave margin] <= 1/(2·kappa_n²) = {:.4e} (halved Chebyshev, symmetric); \
                     <= 1/(1+kappa_n²) = {:.4e} (Cantelli, any distribution); delta over {} agents = {:.4e}",
                    c.alpha_c,
                    c.alpha_n,
                    c.kappa_n,
                    c.per_agent,
                    1.0 / (1.0 + c.kappa_n * c.kappa_n),
                    c.agents,
                    c.delta
                )?;
            }
        }
        Command::Audit(args) => return audit::run(args),
        Command::Bench(args) => bench::run(args)?,
        Command::Render(args) => return render::render(args),
        Command::Replay(args) => return render::replay_cmd(args),
        Command::Echo { endpoint } => junction::server::echo::echo(&endpoint)?,
        Command::Keygen { name } => {
            let (public, secret) = junction::server::curve::keygen(&name)?;
            outln!("public key: {}\nsecret key: {}", public.display(), secret.display())?;
        }
        Command::Serve {
            endpoint,
            threads,
            max_message_bytes,
            max_envs_per_handle,
            max_envs,
            max_handles_per_client,
            max_envs_per_client,
            reserved_envs,
            max_request_cost,
            max_request_work,
            max_road_sensing,
            max_bins,
            max_egos,
            max_plan_steps,
            min_dt,
            max_idm_sub_steps,
            max_warmup_steps,
            max_env_bytes,
            max_reply_bytes,
            max_render_pixels,
            peer_queue,
            send_timeout,
            heartbeat,
            log_level,
            allow_remote,
            token,
            max_connections,
            max_pending,
            idle_timeout,
            curve_secret,
            curve_authorized,
        } => {
            if !allow_remote && !junction::server::is_local_endpoint(&endpoint) {
                bail!(
                    "{endpoint} is not a loopback endpoint: pass --allow-remote to listen on other \
                     addresses (use --curve-secret to encrypt; see docs/security.md)"
                );
            }
            let curve = match (curve_secret, curve_authorized) {
                (Some(secret), Some(dir)) => Some(junction::server::curve::ServerKeys::load(&secret, &dir)?),
                _ => None,
            };
            if !(idle_timeout.is_finite() && idle_timeout >= 0.0) {
                bail!("--idle-timeout must be a non-negative number of seconds");
            }
            if token.as_deref() == Some("") {
                bail!("--token must not be empty");
            }
            if max_connections == 0 || max_pending == 0 {
                bail!("--max-connections and --max-pending must be at least 1");
            }
            let filter = tracing_subscriber::EnvFilter::try_new(&log_level)
                .with_context(|| format!("--log-level '{log_level}' is not a level or filter"))?;
            tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
            if !(heartbeat.is_finite() && heartbeat >= 0.01) {
                bail!("--heartbeat must be at least 0.01 seconds");
            }
            if !(send_timeout.is_finite() && send_timeout > 0.0) {
                bail!("--send-timeout must be a positive number of seconds");
            }
            if peer_queue == 0 {
                bail!("--peer-queue must be at least 1");
            }
            let threads =
                threads.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            if threads == 0 {
                bail!("--threads must be at least 1");
            }
            junction::server::serve(junction::server::ServeOptions {
                endpoint,
                config: junction::server::handler::Config {
                    limits: junction_protocol::Limits {
                        max_message_bytes,
                        max_envs_per_handle,
                        max_envs_total: max_envs,
                        max_handles_per_client,
                        max_envs_per_client,
                        reserved_envs,
                        max_request_cost,
                        max_request_work,
                        max_render_pixels,
                        peer_queue,
                    },
                    threads,
                },
                heartbeat: std::time::Duration::from_secs_f64(heartbeat),
                send_timeout: std::time::Duration::from_secs_f64(send_timeout),
                curve,
                token,
                idle_timeout: (idle_timeout > 0.0).then(|| std::time::Duration::from_secs_f64(idle_timeout)),
                admission: Admission {
                    max_road_sensing,
                    max_bins,
                    max_egos,
                    max_plan_steps,
                    min_dt,
                    max_idm_sub_steps,
                    max_warmup_steps,
                    max_env_bytes,
                    max_reply_bytes,
                },
                connections: junction::server::gate::ConnectionLimits { max_connections, max_pending },
            })?;
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// The action index of go-when-safe's profile `go_accel` (one of the first ego's go_accels);
/// other policies do not use it.
pub(crate) fn go_action(
    sc: &junction::scenario::Scenario,
    policy: PolicyKind,
    go_accel: f64,
) -> Result<usize> {
    // The continuous variant's discrete policies pick from its grid.
    let accels = &sc.ego[0].planned_accels(sc.env.action);
    match accels.iter().position(|a| (a - go_accel).abs() < 1e-9) {
        Some(j) => Ok(j + 1),
        None if policy == PolicyKind::GoWhenSafe => {
            bail!("--go-accel {go_accel} is not one of the scenario's go_accels {accels:?}")
        }
        None => Ok(1),
    }
}
