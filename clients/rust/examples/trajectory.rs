//! Plays a fixed, mask-driven action sequence against a running server and prints one
//! FNV-1a-64 hash per step and env of everything the reply says about that env (observation,
//! mask, reward, flags, bit for bit). `tests/test_determinism.py` plays the same sequence
//! through the Python client and compares the hashes: the two clients must see identical
//! trajectories.
//!
//! ```text
//! target/release/junction serve --endpoint tcp://127.0.0.1:5555 &
//! cargo run --release -p junction-client --example trajectory -- --envs 4 --steps 50
//! ```
//!
//! The action of agent `a` of env `e` at step `k` (1-based) is the offered action number
//! `(k + 3·e + a) mod (number offered)` of the last reply's mask, in index order; 0 when the
//! agent is inactive or nothing is offered.

use clap::Parser;
use junction_client::{Autoreset, Batch, Client, MakeOptions, ResetOptions, Value};
use std::time::Duration;

#[derive(Parser)]
#[command(about = "Per-step trajectory hashes for a fixed action sequence")]
struct Args {
    #[arg(long, default_value = "tcp://127.0.0.1:5555")]
    endpoint: String,
    #[arg(long, default_value = "t-junction-left")]
    scenario: String,
    #[arg(long, default_value_t = 4)]
    envs: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 50)]
    steps: u32,
    /// traffic.density override.
    #[arg(long)]
    density: Option<f64>,
    /// next-step or same-step.
    #[arg(long, default_value = "next-step")]
    autoreset: String,
}

const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
const FNV_PRIME: u64 = 0x0000_0100_0000_01b3;

fn fnv1a(bytes: impl IntoIterator<Item = u8>, mut h: u64) -> u64 {
    for b in bytes {
        h = (h ^ b as u64).wrapping_mul(FNV_PRIME);
    }
    h
}

/// Env `e`'s slice of every block of the reply: obs (f32 LE), mask, reward (f32 LE),
/// terminated, truncated, active.
fn env_hash(b: &Batch, e: usize) -> u64 {
    let mut h = FNV_OFFSET;
    h = fnv1a(
        b.observations().slice(junction_client::ndarray::s![e, .., ..]).iter().flat_map(|x| x.to_le_bytes()),
        h,
    );
    h = fnv1a(b.masks().slice(junction_client::ndarray::s![e, .., ..]).iter().copied(), h);
    h = fnv1a(b.rewards().row(e).iter().flat_map(|x| x.to_le_bytes()), h);
    h = fnv1a(b.terminated().row(e).iter().map(|&x| x as u8), h);
    h = fnv1a(b.truncated().row(e).iter().map(|&x| x as u8), h);
    fnv1a(b.active().row(e).iter().map(|&x| x as u8), h)
}

fn actions(b: &Batch, k: u32) -> Vec<i32> {
    let (masks, active) = (b.masks(), b.active());
    let mut out = Vec::with_capacity(b.num_envs() * b.num_agents());
    for e in 0..b.num_envs() {
        for a in 0..b.num_agents() {
            let offered: Vec<i32> =
                (0..masks.shape()[2]).filter(|&i| masks[[e, a, i]] == 1).map(|i| i as i32).collect();
            out.push(if active[[e, a]] && !offered.is_empty() {
                offered[(k as usize + 3 * e + a) % offered.len()]
            } else {
                0
            });
        }
    }
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args = Args::parse();
    let mode = match args.autoreset.as_str() {
        "next-step" => Autoreset::NextStep,
        "same-step" => Autoreset::SameStep,
        other => return Err(format!("--autoreset {other}: next-step or same-step").into()),
    };
    let mut client = Client::connect(&args.endpoint, Duration::from_secs(60))?;
    let mut opts = MakeOptions::builtin(&args.scenario).num_envs(args.envs).seed(args.seed).autoreset(mode);
    if let Some(d) = args.density {
        opts = opts.set("density", Value::Float(d));
    }
    let envs = client.make(&opts)?;
    let mut batch = client.reset(&envs, &ResetOptions::default())?;
    for k in 0..=args.steps {
        if k > 0 {
            batch = client.step(&envs, &actions(&batch, k))?;
        }
        for e in 0..batch.num_envs() {
            println!("{k} {e} {:016x}", env_hash(&batch, e));
        }
    }
    client.close(envs)?;
    Ok(())
}
