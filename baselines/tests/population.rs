//! The population trainer's science: a net trained alone and the same net trained in a
//! population of 4 (three other specs: other seeds, rewards and z, a density) give the same
//! train.csv and bit-identical weights, target and optimiser state; a population stopped and
//! resumed gives what an uninterrupted one gives.

use junction::scenario::RewardKind;
use junction_baselines::agent::{Agent, ONLINE_FILE, OPTIM_FILE, TARGET_FILE};
use junction_baselines::checkpoint::{self, LOG_FILE};
use junction_baselines::config::DqnConfig;
use junction_baselines::poptrain::{train_population, NetSpec, PopulationOptions};
use junction_baselines::population::Population;
use junction_baselines::remote::RemotePopulation;
use junction_baselines::replay::{BatchBuf, Replay, Transition};
use junction_baselines::scenario::Overrides;
use junction_baselines::source::{InProcess, PopEnvs, Source};
use junction_client::local::{find_binary, LocalServer};
use std::path::{Path, PathBuf};
use std::time::Duration;
use tch::{Device, Tensor};

/// The reference net with a schedule short enough that learning and target copies start early.
fn short_config() -> DqnConfig {
    let mut c = DqnConfig::reference();
    c.dqn.learning_starts = 64;
    c.dqn.target_update = 50;
    c.replay.capacity = 5_000;
    c.explore.decay_episodes = 100;
    c.train.checkpoint_every = 40;
    c
}

fn out_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("junction-population-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

fn spec(reward: RewardKind, z: Option<f64>, density: Option<f64>, seed: u64, out: PathBuf) -> NetSpec {
    let o = Overrides { reward: Some(reward), z, density, margin: None };
    let scenario = junction_baselines::scenario::load("t-junction-left", &o).unwrap();
    NetSpec { scenario, source: ("t-junction-left".into(), o), seed, out, resume: false }
}

fn run(nets: Vec<NetSpec>, episodes: u64, resume: bool) {
    let mut sources: Vec<Box<dyn Source>> = nets
        .iter()
        .map(|n| Box::new(InProcess::new(n.scenario.clone()).unwrap()) as Box<dyn Source>)
        .collect();
    run_in(&mut sources, nets, episodes, resume);
}

fn run_in(envs: &mut dyn PopEnvs, mut nets: Vec<NetSpec>, episodes: u64, resume: bool) {
    tch::set_num_threads(1);
    nets.iter_mut().for_each(|n| n.resume = resume);
    let opts = PopulationOptions {
        nets,
        config: short_config(),
        episodes,
        quiet: true,
        device: Device::Cpu,
        on_episode: None,
    };
    train_population(envs, &opts).unwrap();
}

fn tensors(path: &Path) -> Vec<(String, Vec<f32>)> {
    let mut v: Vec<(String, Vec<f32>)> = Tensor::load_multi(path)
        .unwrap()
        .into_iter()
        .map(|(n, t)| (n, Vec::<f32>::try_from(t.flatten(0, -1)).unwrap()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

/// Everything a net's run leaves that its science is: the log, the weights and the state.
fn assert_same_run(a: &Path, b: &Path) {
    let log = |d: &Path| std::fs::read_to_string(d.join(LOG_FILE)).unwrap();
    assert_eq!(log(a), log(b), "train.csv of {} and {}", a.display(), b.display());
    for f in [ONLINE_FILE, TARGET_FILE, OPTIM_FILE] {
        let (x, y) = (tensors(&a.join(f)), tensors(&b.join(f)));
        assert!(!x.is_empty());
        for ((n, u), (_, v)) in x.iter().zip(&y) {
            let bits = |w: &[f32]| w.iter().map(|f| f.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(u), bits(v), "{f} '{n}' of {} and {}", a.display(), b.display());
        }
    }
    let (sa, sb) = (checkpoint::read_state(a).unwrap(), checkpoint::read_state(b).unwrap());
    assert_eq!(
        (sa.transitions, sa.gradient_steps, &sa.rng_word_pos, sa.totals),
        (sb.transitions, sb.gradient_steps, &sb.rng_word_pos, sb.totals)
    );
}

#[test]
fn a_net_alone_and_in_a_population_of_four_trains_bit_identically() {
    let (alone, together) = (out_dir("alone"), out_dir("four"));
    let episodes = 160;
    run(vec![spec(RewardKind::Margin, Some(-5.0), None, 3, alone.join("net"))], episodes, false);
    // The net sits third, among nets of other seeds, rewards, z and density.
    run(
        vec![
            spec(RewardKind::Braking, None, None, 1, together.join("b1")),
            spec(RewardKind::Margin, Some(-1.0), Some(0.2), 2, together.join("m1")),
            spec(RewardKind::Margin, Some(-5.0), None, 3, together.join("net")),
            spec(RewardKind::Margin, Some(-10.0), None, 4, together.join("m10")),
        ],
        episodes,
        false,
    );
    let state = checkpoint::read_state(&alone.join("net")).unwrap();
    assert!(state.gradient_steps > 100, "the run learns: {} gradient steps", state.gradient_steps);
    assert!(state.gradient_steps > 2 * short_config().dqn.target_update, "targets are copied");
    assert_same_run(&alone.join("net"), &together.join("net"));
    // The other nets are runs of their own (another seed's log differs).
    let log = |d: PathBuf| std::fs::read_to_string(d.join(LOG_FILE)).unwrap();
    assert_ne!(log(together.join("b1")), log(together.join("net")));
    let _ = std::fs::remove_dir_all(&alone);
    let _ = std::fs::remove_dir_all(&together);
}

#[test]
fn a_population_resumed_from_its_checkpoints_equals_an_uninterrupted_one() {
    let (whole, parts) = (out_dir("whole"), out_dir("parts"));
    let nets = |d: &Path| {
        vec![
            spec(RewardKind::Braking, None, None, 5, d.join("b")),
            spec(RewardKind::Margin, Some(-10.0), None, 6, d.join("m")),
        ]
    };
    run(nets(&whole), 120, false);
    run(nets(&parts), 80, false); // a checkpoint boundary (checkpoint_every = 40)
    run(nets(&parts), 120, true);
    for n in ["b", "m"] {
        assert_same_run(&whole.join(n), &parts.join(n));
    }
    let _ = std::fs::remove_dir_all(&whole);
    let _ = std::fs::remove_dir_all(&parts);
}

#[test]
fn a_population_through_one_server_handle_trains_as_in_process() {
    let (local, remote) = (out_dir("local"), out_dir("remote"));
    let nets = |d: &Path| {
        vec![
            spec(RewardKind::Braking, None, None, 7, d.join("b")),
            spec(RewardKind::Margin, Some(-5.0), Some(0.2), 8, d.join("m")),
        ]
    };
    run(nets(&local), 80, false);
    let bin = find_binary()
        .expect("no junction server binary: run `cargo build --release -p junction` or set JUNCTION_BIN");
    let server = LocalServer::start(&bin, 1, Duration::from_secs(30)).expect("start junction serve");
    let specs = nets(&remote);
    let base = junction_baselines::scenario::load("t-junction-left", &Overrides::default()).unwrap();
    let overrides: Vec<Overrides> = specs.iter().map(|n| n.source.1).collect();
    let mut envs = RemotePopulation::connect(server.endpoint(), &base, &overrides).unwrap();
    run_in(&mut envs, specs, 80, false);
    for n in ["b", "m"] {
        assert_same_run(&local.join(n), &remote.join(n));
    }
    let _ = std::fs::remove_dir_all(&local);
    let _ = std::fs::remove_dir_all(&remote);
}

/// A replay of random transitions in the reference layout, and the layout.
fn random_replay(n: usize, seed: u64) -> (junction_baselines::layout::ObsLayout, Replay) {
    use rand::{Rng, SeedableRng};
    let env =
        junction::env::Env::new(junction::scenario::Scenario::load("t-junction-left").unwrap()).unwrap();
    let layout = junction_baselines::layout::ObsLayout::from_spec(env.spec()).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut r = Replay::new(n, layout.obs_len, layout.n_actions);
    for _ in 0..n {
        let obs: Vec<f32> = (0..layout.obs_len).map(|_| rng.random::<f32>()).collect();
        let next: Vec<f32> = (0..layout.obs_len).map(|_| rng.random::<f32>()).collect();
        let mask: Vec<u8> = (0..layout.n_actions).map(|a| u8::from(a == 0 || rng.random_bool(0.5))).collect();
        r.push(&Transition {
            obs: &obs,
            action: rng.random_range(0..layout.n_actions),
            reward: 4.0 * rng.random::<f32>() - 2.0,
            next_obs: &next,
            next_mask: &mask,
            terminal: rng.random_bool(0.3),
        });
    }
    (layout, r)
}

/// The population's hand-written backward and RMSProp are `Agent::learn`'s autograd step: the
/// same net, on the same batches, moves the same way up to rounding (through target copies and
/// clipped gradients), while a wrong gradient would be off by the order of the learning rate.
#[test]
fn a_population_step_is_the_agents_autograd_step_up_to_rounding() {
    let mut config = DqnConfig::reference();
    config.dqn.target_update = 3;
    config.optim.grad_clip_norm = 1.0; // small enough that the clip acts
    steps_like_the_agent(config.clone(), "conv");
    // The other paths of the step: an MLP with two hidden layers and the plain DQN target; a
    // conv net with two hidden layers and centered RMSProp with momentum.
    let mut mlp = config.clone();
    mlp.net.kind = junction_baselines::config::NetKind::Mlp;
    mlp.net.conv.clear();
    mlp.net.hidden = vec![64, 32];
    mlp.dqn.double = false;
    steps_like_the_agent(mlp, "mlp");
    let mut centered = config;
    centered.net.hidden = vec![100, 50];
    centered.optim.centered = true;
    centered.optim.momentum = 0.9;
    steps_like_the_agent(centered, "centered");
}

fn steps_like_the_agent(config: DqnConfig, name: &str) {
    use rand::SeedableRng;
    tch::set_num_threads(1);
    let (layout, replay) = random_replay(500, 11);
    let bs = config.dqn.batch_size;
    let mut agent = Agent::new(config.clone(), layout, 5).unwrap();
    let mut pop = Population::new(config, layout, &[5], Device::Cpu).unwrap();
    let dir = out_dir(&format!("autograd-{name}"));
    let (a0, p0) = (dir.join("agent0"), dir.join("pop0"));
    for d in [&a0, &p0] {
        std::fs::create_dir_all(d).unwrap();
    }
    agent.save_weights(&a0).unwrap();
    pop.save_net(0, &p0).unwrap();
    let weights = |d: &Path| tensors(&d.join(ONLINE_FILE));
    assert_eq!(weights(&a0), weights(&p0), "a population starts from the agent's weights");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    for _ in 0..8 {
        let mut buf = BatchBuf::default();
        replay.sample_into(bs, &mut rng.clone(), &mut buf);
        let la = agent.learn(&replay.sample(bs, &mut rng));
        let lp = pop.learn(&[0], &buf.tensors(1, bs, layout.obs_len, layout.n_actions)).unwrap()[0];
        assert!((la - lp).abs() <= 1e-5 * la.abs().max(1.0), "{name}: loss {la} vs {lp}");
    }
    let (a1, p1) = (dir.join("agent1"), dir.join("pop1"));
    for d in [&a1, &p1] {
        std::fs::create_dir_all(d).unwrap();
    }
    agent.save_weights(&a1).unwrap();
    pop.save_net(0, &p1).unwrap();
    let (before, agent_w, pop_w) = (weights(&a0), weights(&a1), weights(&p1));
    let mut moved = 0f32;
    for (((param, w0), (_, wa)), (_, wp)) in before.iter().zip(&agent_w).zip(&pop_w) {
        for ((x0, xa), xp) in w0.iter().zip(wa).zip(wp) {
            moved = moved.max((xa - x0).abs());
            assert!((xa - xp).abs() <= 2e-6, "{name} '{param}': agent {xa}, population {xp} (from {x0})");
        }
    }
    assert!(moved > 1e-3, "{name}: the nets learn: largest move {moved}");
    let _ = std::fs::remove_dir_all(&dir);
}

/// Every net of a population of 48 that learns in rounds of different sets of nets (all, a
/// consecutive run, scattered ones, one) ends bit-identical to the same net learning alone in a
/// population of one: weights, target and RMSProp state.
#[test]
fn a_nets_steps_do_not_depend_on_which_nets_learn_with_it() {
    use rand::SeedableRng;
    tch::set_num_threads(1);
    let (layout, replay) = random_replay(400, 12);
    let mut config = DqnConfig::reference();
    config.dqn.target_update = 2;
    config.optim.grad_clip_norm = 2.0;
    let bs = config.dqn.batch_size;
    let p = 48;
    let seeds: Vec<u64> = (1..=p as u64).collect();
    let mut all = Population::new(config.clone(), layout, &seeds, Device::Cpu).unwrap();
    let mut alone: Vec<Population> =
        seeds.iter().map(|&s| Population::new(config.clone(), layout, &[s], Device::Cpu).unwrap()).collect();
    let mut rngs: Vec<_> = seeds.iter().map(|&s| rand_chacha::ChaCha8Rng::seed_from_u64(s)).collect();
    let rounds: Vec<Vec<usize>> = vec![
        (0..p).collect(),
        (5..17).collect(),
        vec![0, 3, 4, 30, 47],
        vec![9],
        (0..p).rev().step_by(2).collect(),
    ];
    for nets in rounds.iter().chain(&rounds) {
        let mut buf = BatchBuf::default();
        let mut losses = Vec::new();
        for &i in nets {
            let mut one = BatchBuf::default();
            replay.sample_into(bs, &mut rngs[i], &mut one);
            buf.extend(&one);
            losses.push(
                alone[i].learn(&[0], &one.tensors(1, bs, layout.obs_len, layout.n_actions)).unwrap()[0],
            );
        }
        let together =
            all.learn(nets, &buf.tensors(nets.len(), bs, layout.obs_len, layout.n_actions)).unwrap();
        assert_eq!(together, losses, "losses of nets {nets:?}");
    }
    let dir = out_dir("subsets");
    for (i, one) in alone.iter().enumerate() {
        let (a, b) = (dir.join(format!("all-{i}")), dir.join(format!("alone-{i}")));
        for d in [&a, &b] {
            std::fs::create_dir_all(d).unwrap();
        }
        all.save_net(i, &a).unwrap();
        one.save_net(0, &b).unwrap();
        for f in [ONLINE_FILE, TARGET_FILE, OPTIM_FILE] {
            let bits = |d: &Path| {
                tensors(&d.join(f))
                    .into_iter()
                    .map(|(n, v)| (n, v.iter().map(|x| x.to_bits()).collect::<Vec<_>>()))
                    .collect::<Vec<_>>()
            };
            assert_eq!(bits(&a), bits(&b), "net {i}: {f}");
        }
    }
    assert_eq!(all.gradient_steps, alone.iter().map(|a| a.gradient_steps[0]).collect::<Vec<_>>());
    let _ = std::fs::remove_dir_all(&dir);
}
