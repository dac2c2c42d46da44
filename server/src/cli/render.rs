//! `junction render` (an episode to a PNG or an animated GIF) and `junction replay` (a
//! recording re-run and checked, optionally drawn).

use anyhow::{bail, Context, Result};
use junction::env::Env;
use junction::recording::{replay, Recorder, Recording, RecordingError};
use junction::render::encode::{png, GifWriter};
use junction::render::{Film, Frame, RenderOptions, DEFAULT_HEIGHT, DEFAULT_WIDTH};
use junction::study::play::{play_episode_with, Policy, PolicyKind};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

/// How frames are drawn, shared by `render` and `replay`.
#[derive(clap::Args)]
pub struct FrameArgs {
    /// Frame width, pixels (1 to 4096).
    #[arg(long, default_value_t = DEFAULT_WIDTH)]
    width: u32,
    /// Frame height, pixels (1 to 4096).
    #[arg(long, default_value_t = DEFAULT_HEIGHT)]
    height: u32,
    /// Pixels per metre (default: width / 200 m, the sensing range either way).
    #[arg(long)]
    scale: Option<f64>,
    /// Also draw the traffic's predicted regions (orange).
    #[arg(long)]
    traffic_regions: bool,
    /// A frame per simulation step (smooth, the fast-forwarded go included), not per decision.
    #[arg(long)]
    every_step: bool,
}

impl FrameArgs {
    fn options(&self) -> RenderOptions {
        RenderOptions {
            width: self.width,
            height: self.height,
            scale: self.scale,
            traffic_regions: self.traffic_regions,
        }
    }
}

#[derive(clap::Args)]
pub struct RenderArgs {
    /// Built-in scenario name or path to a TOML file.
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    /// Episode seed (episode i of --episodes uses seed + i).
    /// The same episodes as `reset(seed = seed + i)` through the server; an env that the server
    /// resets itself (autoreset) follows `episode_seed` instead (docs/architecture.md, Seeds).
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, value_enum, default_value = "go-when-safe")]
    policy: PolicyKind,
    /// Acceleration of go-when-safe's go, m/s² (one of the scenario's go_accels).
    #[arg(long, default_value_t = 1.5)]
    go_accel: f64,
    /// Override any scenario field: --set traffic.density=0.3 (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = junction::scenario::parse_override)]
    set: Vec<(String, toml::Value)>,
    /// FILE.png (one frame: the first decision, or the last with --last) or FILE.gif.
    #[arg(long)]
    out: PathBuf,
    /// Episodes in a GIF, one after the other.
    #[arg(long, default_value_t = 1)]
    episodes: u64,
    /// A PNG shows the episode's last frame instead of its first decision.
    #[arg(long)]
    last: bool,
    /// Also save the episode as a recording (JSON, docs/recording.md) for `junction replay`.
    #[arg(long, value_name = "FILE")]
    record: Option<PathBuf>,
    #[command(flatten)]
    frames: FrameArgs,
}

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// A recording (docs/recording.md).
    file: PathBuf,
    /// Draw the replayed episode to this GIF.
    #[arg(long, value_name = "OUT")]
    gif: Option<PathBuf>,
    #[command(flatten)]
    frames: FrameArgs,
}

#[derive(Clone, Copy, PartialEq)]
enum Kind {
    Png,
    Gif,
}

fn kind(path: &Path) -> Result<Kind> {
    match path.extension().and_then(|e| e.to_str()).map(str::to_ascii_lowercase).as_deref() {
        Some("png") => Ok(Kind::Png),
        Some("gif") => Ok(Kind::Gif),
        _ => bail!("{}: the output must end in .png or .gif", path.display()),
    }
}

/// Where frames go: a GIF written as they come, or the one frame a PNG keeps.
struct Output {
    gif: Option<GifWriter<BufWriter<File>>>,
    keep: Option<Frame>,
    keep_last: bool,
    error: Option<anyhow::Error>,
}

impl Output {
    fn new(path: &Path, kind: Kind, opts: &RenderOptions, dt: f64, keep_last: bool) -> Result<Self> {
        let gif = match kind {
            Kind::Gif => {
                let file = File::create(path).with_context(|| format!("cannot create {}", path.display()))?;
                Some(GifWriter::new(BufWriter::new(file), opts.width, opts.height, dt)?)
            }
            Kind::Png => None,
        };
        Ok(Self { gif, keep: None, keep_last, error: None })
    }

    fn take(&mut self, f: &Frame) {
        if let Some(g) = &mut self.gif {
            if self.error.is_none() {
                if let Err(e) = g.push(f) {
                    self.error = Some(e.into());
                }
            }
        } else if self.keep.is_none() || self.keep_last {
            self.keep = Some(f.clone());
        }
    }

    fn finish(self, path: &Path) -> Result<()> {
        if let Some(e) = self.error {
            return Err(e.context(format!("writing {}", path.display())));
        }
        if let Some(g) = self.gif {
            drop(g); // the GIF trailer is written on drop
        } else if let Some(f) = &self.keep {
            std::fs::write(path, png(f)?).with_context(|| format!("cannot write {}", path.display()))?;
        }
        Ok(())
    }
}

pub fn render(args: RenderArgs) -> Result<ExitCode> {
    let out_kind = kind(&args.out)?;
    if args.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    if args.episodes > 1 && out_kind == Kind::Png {
        bail!("a .png holds one frame: use --episodes 1, or a .gif");
    }
    if args.episodes > 1 && args.record.is_some() {
        bail!("--record saves one episode: use --episodes 1 (or `junction simulate --record DIR`)");
    }
    let sc = super::load(&args.scenario, &[], &args.set)?;
    let policy = Policy { kind: args.policy, go_action: super::go_action(&sc, args.policy, args.go_accel)? };
    let opts = args.frames.options();
    opts.check()?;
    let mut output = Output::new(&args.out, out_kind, &opts, sc.time.dt, args.last)?;
    let mut env = Env::new(sc.clone())?;
    let mut film = Film::new(opts, args.frames.every_step, |f: &Frame| output.take(f))?;
    let mut outcomes = Vec::new();
    let mut recorder = None;
    for e in 0..args.episodes {
        let seed = args.seed.wrapping_add(e);
        let mut rec = match &args.record {
            Some(_) => Some(Recorder::new(&sc, seed)?),
            None => None,
        };
        play_episode_with(
            &mut env,
            &policy,
            seed,
            |m| outcomes.push(m.outcome),
            |env, moment| {
                film.observe(env, moment);
                if let Some(r) = rec.as_mut() {
                    r.observe(env, moment);
                }
            },
        )?;
        recorder = rec;
    }
    let frames = film.finish();
    output.finish(&args.out)?;
    let shown = if out_kind == Kind::Png { 1 } else { frames };
    outln!(
        "{}: {shown} frame(s) of {}×{}, {} episode(s): {outcomes:?}",
        args.out.display(),
        opts.width,
        opts.height,
        args.episodes
    )?;
    if let (Some(path), Some(rec)) = (&args.record, recorder) {
        let rec = rec.finish();
        rec.save(path)?;
        outln!("{}: recorded {} steps (seed {})", path.display(), rec.steps.len(), rec.seed)?;
    }
    Ok(ExitCode::SUCCESS)
}

pub fn replay_cmd(args: ReplayArgs) -> Result<ExitCode> {
    let rec = Recording::load(&args.file)?;
    let opts = args.frames.options();
    let dt = rec.scenario()?.time.dt;
    let mut output = match &args.gif {
        Some(path) => {
            if kind(path)? != Kind::Gif {
                bail!("--gif wants a .gif file, not {}", path.display());
            }
            Some(Output::new(path, Kind::Gif, &opts, dt, false)?)
        }
        None => None,
    };
    let mut film = match output.as_mut() {
        Some(o) => Some(Film::new(opts, args.frames.every_step, |f: &Frame| o.take(f))?),
        None => None,
    };
    let result = replay(&rec, |env, moment| {
        if let Some(f) = film.as_mut() {
            f.observe(env, moment);
        }
    });
    let frames = film.map(Film::finish);
    if let (Some(o), Some(path)) = (output, &args.gif) {
        o.finish(path)?;
        outln!("{}: {} frame(s)", path.display(), frames.unwrap_or(0))?;
    }
    match result {
        Ok(r) => {
            outln!(
                "{}: {} steps replayed, every hash equal ({} world steps; outcomes {:?}{})",
                args.file.display(),
                r.steps,
                r.world_steps,
                r.outcomes,
                if r.done { "" } else { "; the episode had not ended" }
            )?;
            Ok(ExitCode::SUCCESS)
        }
        Err(e @ (RecordingError::Mismatch { .. } | RecordingError::Ended { .. })) => {
            eprintln!("{}: NOT identical: {e}", args.file.display());
            Ok(ExitCode::FAILURE)
        }
        Err(e) => Err(e.into()),
    }
}
