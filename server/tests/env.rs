//! The env stage: observation encoding on hand-placed vehicles, the declared layout,
//! the 100-step clock, commitment, invalid actions, both rewards on hand-built and random trials,
//! multi-agent termination and masks, determinism, per-episode options, and no allocation per
//! step. Fixed seeds throughout; no timing.

use junction::env::observe::{encode, normalised_heading, EgoFeatures, Grid};
use junction::env::Outcome;
use junction::env::{Env, EnvError, EpisodeMetrics};
use junction::scenario::{RewardKind, Scenario};
use junction::sensing::kalman::Kalman;
use junction::sensing::Track;
use junction::world::ego::EgoMotion;
use junction::world::road::{EgoId, LaneId};
use junction::world::traffic::{brakes, Vehicle, VehicleId};
use nalgebra::{Matrix4, Vector4};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::{FRAC_PI_2, PI};

#[path = "common/alloc.rs"]
mod alloc;
use alloc::count_allocs;

// ---------------------------------------------------------------------------------------------
// Helpers.

const LEFT: &str = "t-junction-left";
const TWO_EGOS: &str = "t-junction-two-egos";
const FOUR_WAY: &str = "four-way-two-egos";
const ALL: [&str; 4] = [LEFT, "t-junction-right", TWO_EGOS, FOUR_WAY];

fn v<T: Into<toml::Value>>(x: T) -> toml::Value {
    x.into()
}

fn table(overrides: &[(&str, toml::Value)]) -> toml::Table {
    let mut t = toml::Table::new();
    for (k, val) in overrides {
        t.insert(k.to_string(), val.clone());
    }
    t
}

/// The scenario with `overrides`. These tests are about the env's mechanics on hand-placed or
/// sparse traffic, so the shield's phantom traffic beyond the sensing range (which masks the
/// slow go on an empty road) is off unless a test asks for it.
fn scenario(name: &str, overrides: &[(&str, toml::Value)]) -> Scenario {
    let mut t = table(&[("shield.unseen_speed_factor", toml::Value::Float(0.0))]);
    t.extend(table(overrides));
    Scenario::load(name).unwrap().with_overrides(t).unwrap()
}

fn make(name: &str, overrides: &[(&str, toml::Value)]) -> Env {
    Env::new(scenario(name, overrides)).unwrap()
}

fn grid_of(env: &Env) -> Grid {
    let sc = env.scenario();
    Grid {
        lanes: env.world.road.lanes.len(),
        bins: sc.observation.bins as usize,
        range: sc.observation.reach(sc.sensing.range),
        speed_limit: sc.road.speed_limit,
    }
}

/// Centre x of bin `b` of a grid over [−range, +range].
fn bin_centre(g: &Grid, b: usize) -> f64 {
    let width = 2.0 * g.range / g.bins as f64;
    -g.range + (b as f64 + 0.5) * width
}

/// Front-bumper arc length on `lane` of a vehicle whose centre is at world x.
fn front_at_x(env: &Env, lane: usize, x: f64) -> f64 {
    let l = &env.world.road.lanes[lane];
    (x - l.start.x) / l.dir.x + env.scenario().traffic.length / 2.0
}

/// Puts vehicles (centre x, speed) on a lane, front-most first, ids increasing front to back.
fn place(env: &mut Env, lane: usize, cars: &[(f64, f64)]) {
    let mut fronts: Vec<(f64, f64)> = cars.iter().map(|&(x, s)| (front_at_x(env, lane, x), s)).collect();
    fronts.sort_by(|a, b| b.0.total_cmp(&a.0));
    let v0 = env.scenario().road.speed_limit;
    let base = 1000 * (lane as u32 + 1);
    let vehicles = &mut env.world.lanes[lane].vehicles;
    vehicles.clear();
    for (k, (pos, speed)) in fronts.into_iter().enumerate() {
        vehicles.push(Vehicle { id: VehicleId(base + k as u32), pos, speed, v0, braking: false });
    }
}

/// A track with a chosen state (for driving the encoder directly).
fn track(lane: u16, id: u32, x: f64, y: f64, vx: f64, vy: f64) -> Track {
    Track {
        lane: LaneId(lane),
        vehicle: VehicleId(id),
        filter: Kalman { x: Vector4::new(x, y, vx, vy), p: Matrix4::identity() },
        age: 3,
        missed: 0,
        lead: 0.0,
    }
}

const NO_EGO: EgoFeatures =
    EgoFeatures { speed: 0.0, target_speed: 8.0, progress: 0.0, steps_left: 1.0, committed: false };

fn encode_tracks(g: &Grid, tracks: &[Track], ego: &EgoFeatures) -> Vec<f32> {
    let mut out = vec![f32::NAN; g.lanes * g.bins * 3 + 4];
    let mut nearest = vec![0.0; g.lanes * g.bins];
    encode(&mut out, &mut nearest, tracks, g, ego);
    out
}

fn cell(obs: &[f32], g: &Grid, lane: usize, bin: usize) -> [f32; 3] {
    let i = (lane * g.bins + bin) * 3;
    [obs[i], obs[i + 1], obs[i + 2]]
}

/// The agent's grid block and ego vector.
fn agent_obs(env: &Env, agent: usize) -> &[f32] {
    let len = env.spec().obs_len;
    &env.observations()[agent * len..(agent + 1) * len]
}

fn agent_mask(env: &Env, agent: usize) -> &[u8] {
    let n = env.spec().n_actions;
    &env.masks()[agent * n..(agent + 1) * n]
}

fn ego_vec(env: &Env, agent: usize) -> [f32; 4] {
    let o = agent_obs(env, agent);
    let g = o.len() - 4;
    [o[g], o[g + 1], o[g + 2], o[g + 3]]
}

/// A policy that goes with probability `p_go` per step when a go is offered (uniform over the
/// offered goes), else waits; a committed agent repeats its only offered action. No allocation.
fn act(rng: &mut ChaCha8Rng, mask: &[u8], p_go: f64) -> i64 {
    if mask[0] == 0 {
        return mask.iter().position(|&m| m == 1).unwrap_or(0) as i64;
    }
    let gos = mask[1..].iter().filter(|&&m| m == 1).count();
    if gos == 0 || rng.random::<f64>() >= p_go {
        return 0;
    }
    let k = rng.random_range(0..gos);
    (1 + mask[1..].iter().enumerate().filter(|(_, &m)| m == 1).nth(k).unwrap().0) as i64
}

/// Everything an env reports after a reset or step, bit for bit.
#[derive(Debug, Clone, PartialEq)]
struct Snap {
    obs: Vec<u32>,
    mask: Vec<u8>,
    rewards: Vec<u64>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    infos: String,
    done: bool,
    world_step: u64,
}

fn snap(env: &Env) -> Snap {
    Snap {
        obs: env.observations().iter().map(|x| x.to_bits()).collect(),
        mask: env.masks().to_vec(),
        rewards: env.rewards().iter().map(|x| x.to_bits()).collect(),
        terminated: env.terminated().to_vec(),
        truncated: env.truncated().to_vec(),
        infos: format!("{:?}", env.infos()),
        done: env.done(),
        world_step: env.world.step,
    }
}

/// One whole episode with [`act`]: the snapshot after reset and after every step.
fn episode(env: &mut Env, seed: u64, p_go: f64) -> Vec<Snap> {
    env.reset(seed, None).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xabcd);
    let n = env.n_agents();
    let mut out = vec![snap(env)];
    let mut actions = vec![0i64; n];
    while !env.done() {
        for (i, a) in actions.iter_mut().enumerate() {
            *a = act(&mut rng, agent_mask(env, i), p_go);
        }
        env.step(&actions).unwrap();
        out.push(snap(env));
    }
    out
}

fn metrics(env: &Env, agent: usize) -> Option<EpisodeMetrics> {
    env.infos()[agent].episode
}

// ---------------------------------------------------------------------------------------------
// Observation encoding.

#[test]
fn hand_placed_vehicles_land_in_their_bins_with_the_right_channels() {
    for noise in [0.0, 0.3] {
        let mut env = make(LEFT, &[("traffic.density", v(0.0)), ("sensing.position_noise", v(noise))]);
        env.world.reset(7);
        let g = grid_of(&env);
        assert_eq!((g.lanes, g.bins, g.range), (2, 26, 100.0));
        let east_bins = [0usize, 5, 12, 13, 20, 25];
        let west_bins = [1usize, 12, 13, 24];
        let mut east: Vec<(f64, f64)> = east_bins.iter().map(|&b| (bin_centre(&g, b), 10.0)).collect();
        let mut west: Vec<(f64, f64)> = west_bins.iter().map(|&b| (bin_centre(&g, b), 6.0)).collect();
        // Beyond the 100 m grid but inside the 200 m sensor: tracked (the shield uses them),
        // not in the grid; beyond the sensor: never seen.
        assert_eq!(env.scenario().sensing.range, 200.0);
        east.extend([(-101.0, 10.0), (140.0, 10.0), (-201.0, 10.0)]);
        west.extend([(100.6, 6.0), (-160.0, 6.0), (230.0, 6.0)]);
        place(&mut env, 0, &east);
        place(&mut env, 1, &west);
        env.sensors[0].reset();
        env.sensors[0].observe(&env.world);
        assert_eq!(env.sensors[0].tracks.len(), east_bins.len() + west_bins.len() + 4, "noise {noise}");

        let obs = encode_tracks(&g, &env.sensors[0].tracks, &NO_EGO);
        assert!(obs.iter().all(|x| x.is_finite()), "encode writes every element");
        for (lane, bins, heading) in [(0, &east_bins[..], -0.5f32), (1, &west_bins[..], 0.5f32)] {
            for b in 0..g.bins {
                let c = cell(&obs, &g, lane, b);
                if bins.contains(&b) {
                    assert!((c[0] - heading).abs() < 1e-6, "noise {noise} lane {lane} bin {b}: {c:?}");
                    // A new track's velocity is its prior: the lane's speed limit.
                    assert_eq!(c[1], 1.0, "noise {noise} lane {lane} bin {b}: {c:?}");
                    assert_eq!(c[2], 1.0, "noise {noise} lane {lane} bin {b}: {c:?}");
                } else {
                    assert_eq!(c, [0.0; 3], "noise {noise}: lane {lane} bin {b} must be empty");
                }
            }
        }
        assert_eq!(&obs[g.lanes * g.bins * 3..], &[0.0, 0.0, 1.0, 0.0]);
    }
}

#[test]
fn tracked_speed_and_heading_are_normalised_after_the_filter_settles() {
    // Noise-free detections of vehicles moving at constant speed: the filter's velocity
    // converges to the truth, so the speed channel is v / speed_limit.
    let mut env = make(LEFT, &[("traffic.density", v(0.0)), ("sensing.position_noise", v(0.0))]);
    env.world.reset(3);
    let g = grid_of(&env);
    let dt = env.scenario().time.dt;
    let steps = 40;
    // (lane, final bin, speed)
    let cars = [(0usize, 3usize, 4.0), (0, 11, 9.0), (0, 22, 13.4), (1, 2, 13.0), (1, 15, 7.0)];
    for lane in 0..2 {
        let here: Vec<(f64, f64)> = cars
            .iter()
            .filter(|c| c.0 == lane)
            .map(|&(l, b, s)| {
                let dir = env.world.road.lanes[l].dir.x;
                (bin_centre(&g, b) - dir * s * dt * (steps - 1) as f64, s)
            })
            .collect();
        place(&mut env, lane, &here);
    }
    env.sensors[0].reset();
    for k in 0..steps {
        if k > 0 {
            for lane in &mut env.world.lanes {
                for veh in &mut lane.vehicles {
                    veh.pos += veh.speed * dt;
                }
            }
            env.world.step += 1;
        }
        env.sensors[0].observe(&env.world);
    }
    let obs = encode_tracks(&g, &env.sensors[0].tracks, &NO_EGO);
    let mut occupied = 0;
    for &(lane, b, speed) in &cars {
        let c = cell(&obs, &g, lane, b);
        let heading = if lane == 0 { normalised_heading(0.0) } else { normalised_heading(PI) };
        assert!((c[0] - heading).abs() < 1e-6, "lane {lane} bin {b}: {c:?}");
        let expect = (speed / 13.4) as f32;
        assert!((c[1] - expect).abs() < 2e-3, "lane {lane} bin {b}: speed {} vs {expect}", c[1]);
        assert_eq!(c[2], 1.0);
        occupied += 1;
    }
    let total: usize = (0..2).map(|l| (0..g.bins).filter(|&b| cell(&obs, &g, l, b)[2] == 1.0).count()).sum();
    assert_eq!(total, occupied, "no other bin is occupied");
}

#[test]
fn normalised_heading_maps_the_four_directions() {
    assert!((normalised_heading(0.0) + 0.5).abs() < 1e-7, "eastbound");
    assert!((normalised_heading(PI) - 0.5).abs() < 1e-7, "westbound");
    assert!((normalised_heading(-PI) - 0.5).abs() < 1e-7, "westbound, other branch of atan2");
    assert!(normalised_heading(FRAC_PI_2).abs() < 1e-7, "northbound");
    assert!((normalised_heading(-FRAC_PI_2) + 1.0).abs() < 1e-7, "southbound wraps to -1");
}

#[test]
fn encoder_keeps_the_track_nearer_the_junction_and_clamps() {
    let g = Grid { lanes: 2, bins: 26, range: 100.0, speed_limit: 13.4 };
    let width = 200.0 / 26.0;
    // Pairs in one bin: (bin, nearer x, farther x), nearer at 4 m/s, farther at 9 m/s.
    for (b, near, far) in [(20usize, 55.0, 60.5), (5, -55.0, -60.5), (13, 0.5, 7.0), (12, -0.5, -7.0)] {
        assert_eq!(((near + 100.0) / width) as usize, b);
        assert_eq!(((far + 100.0) / width) as usize, b);
        let a = track(0, 1, near, -1.75, 4.0, 0.0);
        let z = track(0, 2, far, -1.75, 9.0, 0.0);
        for tracks in [[a, z], [z, a]] {
            let obs = encode_tracks(&g, &tracks, &NO_EGO);
            let c = cell(&obs, &g, 0, b);
            assert_eq!(c[1], (4.0f64 / 13.4) as f32, "bin {b}: the nearer track wins: {c:?}");
            assert_eq!(c[2], 1.0);
        }
    }
    // Rows are per lane: the same bin on the other lane is its own cell.
    let obs =
        encode_tracks(&g, &[track(0, 1, 55.0, -1.75, 4.0, 0.0), track(1, 2, 55.0, 1.75, -9.0, 0.0)], &NO_EGO);
    assert_eq!(cell(&obs, &g, 0, 20)[1], (4.0f64 / 13.4) as f32);
    assert_eq!(cell(&obs, &g, 1, 20)[1], (9.0f64 / 13.4) as f32);
    assert!((cell(&obs, &g, 1, 20)[0] - 0.5).abs() < 1e-6);
    // Speed saturates at 2; the range edges: −range is in bin 0, +range is outside.
    let obs = encode_tracks(
        &g,
        &[
            track(0, 1, -100.0, -1.75, 40.0, 0.0),
            track(0, 2, 100.0, -1.75, 5.0, 0.0),
            track(0, 3, -100.001, -1.75, 5.0, 0.0),
            track(1, 4, 99.99, 1.75, 0.0, -3.0),
            track(1, 5, 250.0, 1.75, -5.0, 0.0),
        ],
        &NO_EGO,
    );
    assert_eq!(cell(&obs, &g, 0, 0), [-0.5, 2.0, 1.0]);
    assert_eq!(cell(&obs, &g, 0, 25), [0.0; 3], "x = +range is outside the grid");
    assert_eq!(cell(&obs, &g, 1, 25), [-1.0, (3.0f64 / 13.4) as f32, 1.0], "southward wraps to -1");
    let occupied = obs[..156].chunks(3).filter(|c| c[2] == 1.0).count();
    assert_eq!(occupied, 2);
    // Ego vector: speed / target, progress, steps left, committed; each clamped to [0, 1].
    for (ego, want) in [
        (
            EgoFeatures { speed: 4.0, target_speed: 8.0, progress: 0.25, steps_left: 0.37, committed: true },
            [0.5, 0.25, 0.37, 1.0],
        ),
        (
            EgoFeatures { speed: 9.0, target_speed: 8.0, progress: 1.3, steps_left: 1.2, committed: false },
            [1.0, 1.0, 1.0, 0.0],
        ),
        (
            EgoFeatures {
                speed: -1.0,
                target_speed: 8.0,
                progress: -0.2,
                steps_left: -0.01,
                committed: false,
            },
            [0.0, 0.0, 0.0, 0.0],
        ),
    ] {
        let obs = encode_tracks(&g, &[], &ego);
        assert_eq!(&obs[156..], &want, "{ego:?}");
        assert!(obs[..156].iter().all(|&x| x == 0.0), "no tracks: an all-zero grid");
    }
}

#[test]
fn env_observation_of_hand_placed_vehicles_after_one_step() {
    // Through the env: vehicles placed one step short of bin centres (free flow at v0, no
    // dawdling), one wait step, then the observation's grid must show exactly those bins.
    let mut env = make(LEFT, &[("traffic.density", v(0.0)), ("traffic.imperfection", v(0.0))]);
    env.reset(11, None).unwrap();
    assert_eq!(env.world.vehicle_count(), 0);
    assert_eq!(&env.masks()[..4], &[1, 1, 1, 1], "an empty road offers every go");
    assert_eq!(ego_vec(&env, 0), [0.0, 0.0, 1.0, 0.0]);
    let g = grid_of(&env);
    let dt = env.scenario().time.dt;
    let east_bins = [2usize, 10, 18];
    let west_bins = [7usize, 16, 23];
    for (lane, bins, sign) in [(0, &east_bins, 1.0), (1, &west_bins, -1.0)] {
        let cars: Vec<(f64, f64)> =
            bins.iter().map(|&b| (bin_centre(&g, b) - sign * 13.4 * dt, 13.4)).collect();
        place(&mut env, lane, &cars);
    }
    env.step(&[0]).unwrap();
    let obs = agent_obs(&env, 0).to_vec();
    for (lane, bins, heading) in [(0, &east_bins, -0.5f32), (1, &west_bins, 0.5f32)] {
        for b in 0..g.bins {
            let c = cell(&obs, &g, lane, b);
            if bins.contains(&b) {
                assert!(
                    (c[0] - heading).abs() < 1e-6 && c[1] == 1.0 && c[2] == 1.0,
                    "lane {lane} bin {b}: {c:?}"
                );
            } else {
                assert_eq!(c, [0.0; 3], "lane {lane} bin {b}");
            }
        }
    }
    let cap = env.scenario().time.decision_steps as f64;
    assert_eq!(ego_vec(&env, 0), [0.0, 0.0, ((cap - 1.0) / cap) as f32, 0.0]);
    // It is the encoding of the ego's own tracks.
    let from_tracks = encode_tracks(&g, &env.sensors[0].tracks, &NO_EGO);
    assert_eq!(&obs[..156], &from_tracks[..156]);
}

#[test]
fn the_grid_is_built_from_the_agents_own_tracks_never_the_truth() {
    for name in ALL {
        let mut env = make(name, &[("traffic.density", v(0.25)), ("env.fast_forward", v(false))]);
        let g = grid_of(&env);
        let grid_len = g.lanes * g.bins * 3;
        let mut nearest = vec![0.0; g.lanes * g.bins];
        let mut buf = vec![0.0f32; env.spec().obs_len];
        let mut differs_from_truth = 0usize;
        let mut checked = 0usize;
        for seed in 0..20 {
            env.reset(seed, None).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut actions = vec![0i64; env.n_agents()];
            loop {
                for i in 0..env.n_agents() {
                    encode(&mut buf, &mut nearest, &env.sensors[i].tracks, &g, &NO_EGO);
                    assert_eq!(
                        &agent_obs(&env, i)[..grid_len],
                        &buf[..grid_len],
                        "{name} seed {seed} agent {i}"
                    );
                    checked += 1;
                    // The speed channel of each occupied bin vs. the true speed of a vehicle there.
                    for t in &env.sensors[i].tracks {
                        let truth = env.world.lanes[t.lane.0 as usize]
                            .vehicles
                            .iter()
                            .find(|x| x.id == t.vehicle)
                            .unwrap();
                        let b = ((t.position().x + g.range) / (2.0 * g.range / g.bins as f64)).floor();
                        if (0.0..g.bins as f64).contains(&b) {
                            let c = cell(agent_obs(&env, i), &g, t.lane.0 as usize, b as usize);
                            if (c[1] - (truth.speed / g.speed_limit) as f32).abs() > 1e-4 {
                                differs_from_truth += 1;
                            }
                        }
                    }
                }
                if env.done() {
                    break;
                }
                for (i, a) in actions.iter_mut().enumerate() {
                    *a = act(&mut rng, agent_mask(&env, i), 0.1);
                }
                env.step(&actions).unwrap();
            }
        }
        assert!(checked > 200, "{name}: {checked}");
        assert!(differs_from_truth > 100, "{name}: the observation follows the estimates, not the truth");
    }
}

// ---------------------------------------------------------------------------------------------
// The declared layout.

#[test]
fn spec_declares_the_layout_that_encode_writes() {
    for name in ALL {
        let env = make(name, &[]);
        let spec = env.spec();
        let n = env.n_agents();
        assert_eq!(spec.obs_len, 2 * 26 * 3 + 4, "{name}");
        assert_eq!(spec.obs_len, 160);
        assert_eq!(spec.n_actions, 4);
        assert_eq!(spec.go_accels, vec![0.5, 1.0, 1.5]);
        assert_eq!(spec.lanes, vec!["eastbound".to_string(), "westbound".to_string()]);
        assert_eq!(spec.bins, 26);
        assert_eq!(spec.decision_steps, 100);
        assert_eq!(spec.dt, 0.2);
        assert_eq!(spec.agents.len(), n);
        assert_eq!(spec.agents, env.scenario().ego.iter().map(|e| e.name.clone()).collect::<Vec<_>>());
        assert_eq!(env.observations().len(), n * spec.obs_len);
        assert_eq!(env.masks().len(), n * spec.n_actions);
        assert_eq!(env.rewards().len(), n);
        assert_eq!(spec.obs_fields.len(), 2);
        let (grid, ego) = (&spec.obs_fields[0], &spec.obs_fields[1]);
        assert_eq!((grid.name.as_str(), grid.offset, grid.shape.clone()), ("grid", 0, vec![2, 26, 3]));
        assert_eq!(grid.labels, vec!["heading", "speed", "occupied"]);
        assert_eq!((grid.low, grid.high), (-1.0, 2.0));
        assert_eq!((ego.name.as_str(), ego.offset, ego.shape.clone()), ("ego", 156, vec![4]));
        assert_eq!(ego.labels, vec!["speed", "progress", "steps_left", "committed"]);
        assert_eq!((ego.low, ego.high), (0.0, 1.0));
        // The fields tile the observation.
        let sizes: usize = spec.obs_fields.iter().map(|f| f.shape.iter().product::<usize>()).sum();
        assert_eq!(sizes, spec.obs_len);
        assert_eq!(ego.offset, grid.shape.iter().product::<usize>());

        // Every (lane, bin, channel) lands where the declared row-major shape puts it.
        let g = grid_of(&env);
        for (lane, b) in [(0usize, 0usize), (0, 17), (1, 4), (1, 25)] {
            let y = if lane == 0 { -1.75 } else { 1.75 };
            let vx = if lane == 0 { 6.7 } else { -6.7 };
            let ego_f = EgoFeatures {
                speed: 2.0,
                target_speed: 8.0,
                progress: 0.75,
                steps_left: 0.5,
                committed: true,
            };
            let obs = encode_tracks(&g, &[track(lane as u16, 1, bin_centre(&g, b), y, vx, 0.0)], &ego_f);
            assert_eq!(obs.len(), spec.obs_len);
            let at = |c: usize| grid.offset + (lane * grid.shape[1] + b) * grid.shape[2] + c;
            assert!((obs[at(0)] - [-0.5f32, 0.5][lane]).abs() < 1e-6);
            assert_eq!(obs[at(1)], 0.5);
            assert_eq!(obs[at(2)], 1.0);
            let nonzero: Vec<usize> = (0..ego.offset).filter(|&i| obs[i] != 0.0).collect();
            assert_eq!(nonzero, vec![at(0), at(1), at(2)]);
            assert_eq!(&obs[ego.offset..ego.offset + 4], &[0.25, 0.75, 0.5, 1.0]);
        }
    }
}

#[test]
fn every_observed_value_lies_in_its_declared_range() {
    for name in ALL {
        let mut env = make(name, &[("traffic.density", v(0.3)), ("env.fast_forward", v(false))]);
        let spec = env.spec().clone();
        let mut seen_committed = false;
        for seed in 0..15 {
            for s in episode(&mut env, 100 + seed, 0.2) {
                for agent in s.obs.chunks(spec.obs_len) {
                    for f in &spec.obs_fields {
                        let len: usize = f.shape.iter().product();
                        for &bits in &agent[f.offset..f.offset + len] {
                            let x = f32::from_bits(bits);
                            assert!(x.is_finite() && x >= f.low && x <= f.high, "{name} {}: {x}", f.name);
                        }
                    }
                    // Occupied is exactly 0 or 1, committed too.
                    for c in agent[..156].chunks(3) {
                        let occ = f32::from_bits(c[2]);
                        assert!(occ == 0.0 || occ == 1.0);
                        if occ == 0.0 {
                            assert_eq!((f32::from_bits(c[0]), f32::from_bits(c[1])), (0.0, 0.0));
                        }
                    }
                    let committed = f32::from_bits(agent[159]);
                    assert!(committed == 0.0 || committed == 1.0);
                    seen_committed |= committed == 1.0;
                }
                assert!(s.mask.iter().all(|&m| m <= 1));
            }
        }
        assert!(seen_committed, "{name}");
    }
}

// ---------------------------------------------------------------------------------------------
// The clock.

#[test]
fn reset_stops_at_the_first_moment_a_go_is_offered() {
    for start in ["placed", "warm-up"] {
        let sc = scenario(LEFT, &[("traffic.density", v(0.25)), ("env.start", v(start))]);
        let warmup = sc.fresh_start_steps();
        let sensed = ((sc.sensing.warmup / sc.time.dt).round() as u64).min(warmup);
        assert!(sensed < warmup);
        let mut env = Env::new(sc.clone()).unwrap();
        let mut manual = Env::new(sc).unwrap();
        let mut waited_somewhere = 0;
        for seed in 0..40 {
            env.reset(seed, None).unwrap();
            assert!(env.masks()[1..4].contains(&1), "seed {seed}: the first observation offers a go");
            assert!(env.decision(0).any_go());
            // The same thing by hand: the start, then advance until the shield first offers a go.
            manual.world.reset(seed);
            if start == "placed" {
                manual.world.place_traffic();
            }
            for s in &mut manual.sensors {
                s.reset();
            }
            // Traffic alone, then traffic and sensors for the last `sensing.warmup` seconds.
            for _ in 0..warmup - sensed {
                manual.world.step();
            }
            for _ in 0..sensed {
                manual.advance();
            }
            let mut waits = 0;
            while !manual.decide(EgoId(0)).any_go() {
                manual.advance();
                waits += 1;
            }
            assert_eq!(env.world.step, warmup + waits, "{start} seed {seed}");
            // (Debug, since unchecked profiles carry a NaN δ.)
            assert_eq!(format!("{:?}", env.decision(0)), format!("{:?}", manual.decide(EgoId(0))));
            assert_eq!(format!("{:?}", env.world.lanes), format!("{:?}", manual.world.lanes));
            assert_eq!(env.world.truth, manual.world.truth);
            waited_somewhere += (waits > 0) as u32;
            // The clock is full at the first observation.
            assert_eq!(ego_vec(&env, 0)[2], 1.0);
        }
        assert!(
            waited_somewhere >= 5,
            "{start}: dense traffic must sometimes delay the first go: {waited_somewhere}"
        );
    }
}

#[test]
fn without_start_wait_the_clock_starts_right_after_warm_up() {
    let mut env = make(LEFT, &[("traffic.density", v(0.5)), ("time.max_start_wait", v(0.0))]);
    let warmup = env.scenario().fresh_start_steps();
    let mut no_go = 0;
    for seed in 0..60 {
        env.reset(seed, None).unwrap();
        assert_eq!(env.world.step, warmup);
        no_go += !env.masks()[1..4].contains(&1) as u32;
    }
    assert!(no_go > 0, "some first observations offer no go when the start wait is 0");
}

#[test]
fn waiting_times_out_after_exactly_the_decision_steps() {
    for (steps, ff) in [(100u32, true), (100, false), (7, true)] {
        let mut env = make(
            LEFT,
            &[
                ("traffic.density", v(0.2)),
                ("time.decision_steps", v(steps as i64)),
                ("env.fast_forward", v(ff)),
            ],
        );
        for seed in [1u64, 2, 3] {
            env.reset(seed, None).unwrap();
            let start = env.world.step;
            for k in 1..=steps {
                assert!(!env.done());
                env.step(&[0]).unwrap();
                assert_eq!(env.world.step, start + k as u64, "a wait is one world step");
                assert!(!env.infos()[0].replaced);
                let last = k == steps;
                assert_eq!(env.terminated()[0], last, "steps {steps} seed {seed} k {k}");
                assert!(!env.truncated()[0]);
                let cap = steps as f64;
                assert_eq!(ego_vec(&env, 0)[2], ((cap - k as f64) / cap) as f32, "steps_left after {k}");
                if !last {
                    assert_eq!(metrics(&env, 0), None);
                    assert!(env.masks()[0] == 1, "wait is always offered while waiting");
                }
            }
            let m = metrics(&env, 0).expect("timeout reports metrics");
            assert_eq!(m.outcome, Outcome::Timeout);
            assert_eq!(m.decision_steps, steps);
            assert_eq!(m.time_to_go, None);
            assert_eq!(m.delta_at_go, None);
            assert_eq!(m.env_steps, start + steps as u64);
            assert!(env.done());
            assert_eq!(env.masks(), &[0, 0, 0, 0], "a finished agent is offered nothing");
            assert_eq!(env.step(&[0]), Err(EnvError::EpisodeOver));
        }
    }
}

#[test]
fn a_go_on_the_last_decision_step_is_not_a_timeout() {
    let mut env = make(LEFT, &[("traffic.density", v(0.0)), ("env.fast_forward", v(false))]);
    env.reset(5, None).unwrap();
    for _ in 0..99 {
        env.step(&[0]).unwrap();
    }
    assert_eq!(ego_vec(&env, 0)[2], (1.0f64 / 100.0) as f32);
    env.step(&[1]).unwrap();
    assert!(!env.terminated()[0]);
    assert_eq!(ego_vec(&env, 0)[3], 1.0);
    while !env.done() {
        env.step(&[1]).unwrap();
    }
    let m = metrics(&env, 0).unwrap();
    assert_eq!((m.outcome, m.decision_steps, m.time_to_go), (Outcome::Success, 100, Some(99)));
}

// ---------------------------------------------------------------------------------------------
// Commitment and fast-forward.

#[test]
fn after_a_go_only_the_committed_action_is_offered_and_others_are_ignored() {
    for go in 1..=3usize {
        let mk = || make(LEFT, &[("traffic.density", v(0.0)), ("env.fast_forward", v(false))]);
        let (mut env, mut twin) = (mk(), mk());
        env.reset(21, None).unwrap();
        twin.reset(21, None).unwrap();
        let plan_steps = env.shield.plans[0][go - 1].steps.unwrap();
        let accel = env.scenario().ego[0].go_accels[go - 1];
        let (dt, target) = (env.scenario().time.dt, env.scenario().ego[0].target_speed);
        env.step(&[go as i64]).unwrap();
        twin.step(&[go as i64]).unwrap();
        let mut expect_mask = [0u8; 4];
        expect_mask[go] = 1;
        let mut k = 1;
        let mut prev_progress = 0.0;
        while !env.done() {
            assert_eq!(env.masks(), &expect_mask, "go {go} step {k}");
            let e = ego_vec(&env, 0);
            assert_eq!(e[3], 1.0, "committed");
            let speed = ((accel * dt * k as f64).min(target) / target) as f32;
            assert!((e[0] - speed).abs() < 1e-6, "speed after {k} steps: {} vs {speed}", e[0]);
            assert!(e[1] > prev_progress || e[1] == 1.0);
            prev_progress = e[1];
            assert_eq!(e[2], (99.0f64 / 100.0) as f32, "the clock stops at the go");
            assert!(matches!(env.world.egos[0].motion, EgoMotion::Driving { accel: a } if a == accel));
            // Any other action is ignored (and not reported as replaced).
            let other = [0i64, 1, 2, 3][(k + go) % 4];
            let before = env.world.step;
            env.step(&[other]).unwrap();
            twin.step(&[go as i64]).unwrap();
            assert_eq!(env.world.step, before + 1, "one world step per env step");
            assert!(!env.infos()[0].replaced);
            assert_eq!(snap(&env), snap(&twin), "go {go} step {k}");
            k += 1;
        }
        let m = metrics(&env, 0).unwrap();
        assert_eq!(m.outcome, Outcome::Success);
        assert_eq!(k as u32, plan_steps, "steps from the go to success = the shield's plan");
        assert_eq!((m.decision_steps, m.time_to_go), (1, Some(0)));
        assert_eq!(ego_vec(&env, 0)[1], 1.0);
    }
}

#[test]
fn fast_forward_returns_the_outcome_in_the_go_step() {
    let mut env = make(LEFT, &[("traffic.density", v(0.0))]);
    assert!(env.scenario().env.fast_forward, "on by default");
    env.reset(4, None).unwrap();
    let start = env.world.step;
    env.step(&[3]).unwrap();
    assert!(env.terminated()[0] && env.done());
    let m = metrics(&env, 0).unwrap();
    assert_eq!(m.outcome, Outcome::Success);
    assert_eq!(env.world.step - start, env.shield.plans[0][2].steps.unwrap() as u64);
    assert_eq!(env.rewards()[0], 1.0);
    assert_eq!(m.episode_return, 1.0);
    assert_eq!(ego_vec(&env, 0)[3], 1.0);
}

#[test]
fn fast_forward_changes_only_how_many_steps_the_agent_sees() {
    // Same seeds and decisions with and without fast-forward: the same trials.
    let mk = |ff: bool| make(LEFT, &[("traffic.density", v(0.2)), ("env.fast_forward", v(ff))]);
    let (mut fast, mut slow) = (mk(true), mk(false));
    let mut calls = (0u64, 0u64);
    let mut outcomes = [0u32; 3];
    for seed in 0..60 {
        let mut finals = Vec::new();
        for (env, n) in [(&mut fast, &mut calls.0), (&mut slow, &mut calls.1)] {
            env.reset(seed, None).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // Decide only while waiting, so both envs draw the same numbers.
            while !env.done() {
                let a = if env.masks()[0] == 1 { act(&mut rng, &env.masks()[..4], 0.025) } else { 0 };
                env.step(&[a]).unwrap();
                *n += 1;
            }
            finals.push(metrics(env, 0).unwrap());
        }
        assert_eq!(finals[0], finals[1], "seed {seed}");
        outcomes[finals[0].outcome as usize] += 1;
    }
    assert!(calls.1 > calls.0 + 500, "{calls:?}");
    assert!(outcomes[0] > 20 && outcomes[2] > 0, "successes and timeouts both occur: {outcomes:?}");
}

// ---------------------------------------------------------------------------------------------
// Invalid actions.

#[test]
fn out_of_range_actions_are_refused_and_change_nothing() {
    let mk = || make(LEFT, &[("traffic.density", v(0.2)), ("env.fast_forward", v(false))]);
    for seed in [8u64, 9] {
        let (mut env, mut twin) = (mk(), mk());
        env.reset(seed, None).unwrap();
        twin.reset(seed, None).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut k = 0;
        while !env.done() {
            if k % 3 == 0 {
                let before = snap(&env);
                for bad in [4i64, -1, 1000, i64::MIN] {
                    assert_eq!(env.step(&[bad]), Err(EnvError::ActionRange { agent: 0, action: bad, n: 4 }));
                    assert_eq!(snap(&env), before);
                }
                assert_eq!(env.step(&[]), Err(EnvError::ActionCount { expected: 1, got: 0 }));
                assert_eq!(env.step(&[0, 0]), Err(EnvError::ActionCount { expected: 1, got: 2 }));
                assert_eq!(snap(&env), before);
            }
            let a = act(&mut rng, &env.masks()[..4], 0.05);
            env.step(&[a]).unwrap();
            twin.step(&[a]).unwrap();
            assert_eq!(snap(&env), snap(&twin), "seed {seed} step {k}");
            k += 1;
        }
        assert!(k > 10);
    }
    let mut two = make(TWO_EGOS, &[]);
    two.reset(1, None).unwrap();
    assert_eq!(two.step(&[0]), Err(EnvError::ActionCount { expected: 2, got: 1 }));
    assert_eq!(two.step(&[0, 4]), Err(EnvError::ActionRange { agent: 1, action: 4, n: 4 }));
}

#[test]
fn stepping_outside_an_episode_is_an_error() {
    let mut env = make(LEFT, &[("traffic.density", v(0.0))]);
    assert_eq!(env.step(&[0]), Err(EnvError::EpisodeOver), "before the first reset");
    assert!(!env.done());
    env.reset(1, None).unwrap();
    env.step(&[1]).unwrap();
    assert!(env.done());
    let before = snap(&env);
    assert_eq!(env.step(&[0]), Err(EnvError::EpisodeOver));
    assert_eq!(snap(&env), before);
    env.reset(2, None).unwrap();
    assert!(!env.done());
    env.step(&[0]).unwrap();
}

/// Steps a dense road with wait until the shield masks some go; returns that go.
fn until_a_go_is_masked(env: &mut Env, twin: &mut Env) -> usize {
    for _ in 0..100 {
        if let Some(g) = (1..4).find(|&a| env.masks()[a] == 0) {
            return g;
        }
        env.step(&[0]).unwrap();
        twin.step(&[0]).unwrap();
    }
    panic!("no masked go within a trial");
}

#[test]
fn an_action_not_offered_becomes_wait_and_is_reported() {
    let mk = || make(LEFT, &[("traffic.density", v(0.5)), ("env.fast_forward", v(false))]);
    let mut replaced = 0;
    for seed in 0..10 {
        let (mut env, mut twin) = (mk(), mk());
        env.reset(seed, None).unwrap();
        twin.reset(seed, None).unwrap();
        while !env.done() {
            let Some(g) = (1..4).find(|&a| env.masks()[a] == 0) else {
                env.step(&[0]).unwrap();
                twin.step(&[0]).unwrap();
                continue;
            };
            env.step(&[g as i64]).unwrap();
            twin.step(&[0]).unwrap();
            assert!(env.infos()[0].replaced, "seed {seed}");
            assert!(!twin.infos()[0].replaced);
            assert_eq!(env.world.egos[0].motion, EgoMotion::Waiting);
            let (mut a, mut b) = (snap(&env), snap(&twin));
            assert_ne!(a.infos, b.infos);
            a.infos.clear();
            b.infos.clear();
            assert_eq!(a, b, "a replaced action is exactly a wait");
            replaced += 1;
            if env.done() {
                break;
            }
            // The next step reports no replacement.
            env.step(&[0]).unwrap();
            twin.step(&[0]).unwrap();
            assert!(!env.infos()[0].replaced);
        }
    }
    assert!(replaced > 10, "{replaced}");
}

#[test]
fn with_invalid_action_error_a_masked_go_is_refused() {
    let mk = || {
        make(
            LEFT,
            &[
                ("traffic.density", v(0.5)),
                ("env.fast_forward", v(false)),
                ("env.invalid_action", v("error")),
            ],
        )
    };
    let (mut env, mut twin) = (mk(), mk());
    env.reset(3, None).unwrap();
    twin.reset(3, None).unwrap();
    let g = until_a_go_is_masked(&mut env, &mut twin);
    let before = snap(&env);
    let mask = env.masks()[..4].to_vec();
    assert_eq!(env.step(&[g as i64]), Err(EnvError::NotOffered { agent: 0, action: g, mask }));
    assert_eq!(snap(&env), before, "a refused step changes nothing");
    for _ in 0..5 {
        if env.done() {
            break;
        }
        env.step(&[0]).unwrap();
        twin.step(&[0]).unwrap();
        assert_eq!(snap(&env), snap(&twin));
    }
}

// ---------------------------------------------------------------------------------------------
// Rewards.

/// Agent `i`'s distance to traffic now, as the trial's d counts it: the smallest footprint gap
/// (capped) to a vehicle on a lane whose conflict zone the ego has not yet left.
fn trial_gap(env: &Env, i: usize) -> f64 {
    let path = &env.world.road.paths[i];
    let s = env.world.egos[i].s;
    path.conflicts
        .iter()
        .filter(|c| s <= c.ego_exit)
        .map(|c| env.world.truth[i].lane_gap[c.lane.0 as usize])
        .fold(env.scenario().metrics.distance_cap, f64::min)
}

/// Per-step bookkeeping of one agent over a trial, computed outside the env.
#[derive(Debug, Default)]
struct Tally {
    reward_sum: f64,
    braking: u64,
    min_gap: f64,
    steps: u32,
}

/// Plays one trial (single agent, fast-forward off) and checks the per-step rewards.
fn tallied_trial(env: &mut Env, seed: u64, p_go: f64) -> (EpisodeMetrics, Tally) {
    let spec = env.scenario().reward;
    env.reset(seed, None).unwrap();
    assert_eq!(env.rewards()[0], 0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    // d: while waiting, over the waiting steps; once it goes, from the moment of the go on.
    let mut t = Tally { min_gap: trial_gap(env, 0), ..Tally::default() };
    let mut went = false;
    loop {
        let a = act(&mut rng, &env.masks()[..4], p_go);
        if a > 0 && !went {
            went = true;
            t.min_gap = trial_gap(env, 0);
        }
        env.step(&[a]).unwrap();
        t.steps += 1;
        t.reward_sum += env.rewards()[0];
        t.braking += env.world.braking as u64;
        t.min_gap = t.min_gap.min(trial_gap(env, 0));
        let per_step = match spec.kind {
            RewardKind::Braking => spec.braking.per_braking_step * env.world.braking as f64,
            RewardKind::Margin => 0.0,
        };
        if env.done() {
            return (metrics(env, 0).unwrap(), t);
        }
        assert_eq!(env.rewards()[0], per_step, "a penalty is paid in the step it happens");
    }
}

#[test]
fn reward_b_is_success_plus_the_braking_penalty_per_trial() {
    let mut env = make(LEFT, &[("traffic.density", v(0.25)), ("env.fast_forward", v(false))]);
    let b = env.scenario().reward.braking;
    let (mut successes, mut timeouts, mut braked) = (0, 0, 0);
    for seed in 0..150 {
        let (m, t) = tallied_trial(&mut env, 1000 + seed, 0.04);
        assert_eq!(m.braking_steps, t.braking, "seed {seed}");
        assert_eq!(m.min_distance, t.min_gap, "seed {seed}");
        assert!(m.min_distance <= 50.0);
        assert!((t.reward_sum - m.episode_return).abs() < 1e-9, "seed {seed}");
        let terminal = match m.outcome {
            Outcome::Success => b.success,
            Outcome::Timeout => b.timeout,
            Outcome::Collision => b.collision,
        };
        let paper = terminal + b.per_braking_step * m.braking_steps as f64;
        assert!((m.episode_return - paper).abs() < 1e-9, "seed {seed}: {m:?}");
        assert_ne!(m.outcome, Outcome::Collision);
        successes += (m.outcome == Outcome::Success) as u32;
        timeouts += (m.outcome == Outcome::Timeout) as u32;
        braked += (m.braking_steps > 0) as u32;
        if m.outcome == Outcome::Timeout {
            assert_eq!((t.steps, m.decision_steps), (100, 100), "seed {seed}");
        } else {
            // The go is a decision step and the first world step of the drive.
            assert!(t.steps >= m.decision_steps, "seed {seed}");
        }
    }
    assert!(successes > 30 && timeouts > 5 && braked > 20, "{successes} {timeouts} {braked}");
    assert_eq!((b.success, b.per_braking_step, b.timeout), (1.0, -0.1, 0.0), "the paper's reward B");
}

#[test]
fn reward_b_episode_return_matches_with_fast_forward() {
    let mut env = make(LEFT, &[("traffic.density", v(0.25))]);
    let mut braked = 0;
    for seed in 0..100 {
        let steps = episode(&mut env, 500 + seed, 0.3);
        let sum: f64 = steps.iter().map(|s| f64::from_bits(s.rewards[0])).sum();
        let m = metrics(&env, 0).unwrap();
        assert!((sum - m.episode_return).abs() < 1e-9);
        let success = if m.outcome == Outcome::Success { 1.0 } else { 0.0 };
        assert!((m.episode_return - (success - 0.1 * m.braking_steps as f64)).abs() < 1e-9, "{m:?}");
        braked += (m.braking_steps > 0) as u32;
    }
    assert!(braked > 10);
}

#[test]
fn reward_m_pays_the_margin_on_success_and_z_on_timeout() {
    let mut env = make(
        LEFT,
        &[
            ("traffic.density", v(0.25)),
            ("env.fast_forward", v(false)),
            ("reward.kind", v("margin")),
            ("reward.margin.timeout", v(-5.0)),
        ],
    );
    let (mut successes, mut timeouts, mut below_cap) = (0, 0, 0);
    for seed in 0..150 {
        let (m, t) = tallied_trial(&mut env, 2000 + seed, 0.05);
        assert_eq!(m.min_distance, t.min_gap);
        assert!((t.reward_sum - m.episode_return).abs() < 1e-12);
        match m.outcome {
            Outcome::Success => {
                assert_eq!(m.episode_return, 0.1 * (m.min_distance - 10.0), "seed {seed}");
                assert!(m.min_distance <= 50.0);
                successes += 1;
                below_cap += (m.min_distance < 50.0) as u32;
            }
            Outcome::Timeout => {
                assert_eq!(m.episode_return, -5.0, "z");
                timeouts += 1;
            }
            Outcome::Collision => panic!("seed {seed}: collision inside the shield"),
        }
    }
    assert!(successes > 30 && timeouts > 5 && below_cap > 10, "{successes} {timeouts} {below_cap}");
    // A pure wait policy: every step pays 0 until the timeout pays z.
    env.reset(1, None).unwrap();
    for k in 1..=100 {
        env.step(&[0]).unwrap();
        assert_eq!(env.rewards()[0], if k == 100 { -5.0 } else { 0.0 });
    }
}

#[test]
fn collisions_without_the_shield_pay_the_collision_penalty() {
    for (kind, penalty) in [("braking", -1.0), ("margin", -10.0)] {
        let mut env = make(
            LEFT,
            &[
                ("traffic.density", v(0.4)),
                ("shield.enabled", v(false)),
                ("env.fast_forward", v(false)),
                ("reward.kind", v(kind)),
            ],
        );
        let mut collisions = 0;
        for seed in 0..100 {
            let (m, t) = tallied_trial(&mut env, 3000 + seed, 0.5);
            assert!((t.reward_sum - m.episode_return).abs() < 1e-9);
            if m.outcome == Outcome::Collision {
                collisions += 1;
                assert_eq!(m.min_distance, 0.0);
                let expect = if kind == "braking" { penalty - 0.1 * m.braking_steps as f64 } else { penalty };
                assert!((m.episode_return - expect).abs() < 1e-9, "{kind} seed {seed}: {m:?}");
                assert!(env.terminated()[0] && !env.truncated()[0]);
            }
        }
        assert!(collisions > 5, "{kind}: {collisions}");
    }
}

/// A hand-built trial: an empty road, one westbound car `x0` m east of the centre at the speed
/// limit, and a go at 1.5 m/s² into its lane. Returns the metrics, the braking counted from
/// the car's speeds by the brake-light rule, the per-step reward sum and the smallest gap seen.
fn hand_built_trial(kind: &str, x0: f64, shield: bool) -> (EpisodeMetrics, u64, f64, f64) {
    let mut env = make(
        LEFT,
        &[
            ("traffic.density", v(0.0)),
            ("traffic.imperfection", v(0.0)),
            ("shield.enabled", v(shield)),
            ("env.fast_forward", v(false)),
            ("reward.kind", v(kind)),
        ],
    );
    env.reset(1, None).unwrap();
    place(&mut env, 1, &[(x0, 13.4)]);
    let rule = env.scenario().traffic.brake_light;
    let dt = env.scenario().time.dt;
    // d counts the car from the go on, while the ego has not yet left the car's lane's conflict.
    let exit = env.world.road.paths[0].conflicts.iter().find(|c| c.lane == LaneId(1)).unwrap().ego_exit;
    let gap_now = |env: &Env| {
        if env.world.egos[0].s > exit {
            return 50.0;
        }
        let car = env.world.road.lanes[1].vehicle_footprint(env.world.lanes[1].vehicles[0].pos, 5.0, 1.8);
        env.world.ego_footprint(EgoId(0)).gap(&car).min(50.0)
    };
    let (mut braking, mut sum, mut gap, mut went) = (0u64, 0.0, 50.0f64, false);
    // A wait first, so that the sensor and the shield see the car; then the fastest offered go.
    let mut action = 0;
    while !env.done() {
        if action > 0 && !went {
            went = true;
            gap = gap_now(&env);
        }
        let before = env.world.lanes[1].vehicles[0].speed;
        env.step(&[action]).unwrap();
        action = act_first_go(&env.masks()[..4]);
        let after = env.world.lanes[1].vehicles[0].speed;
        braking += brakes(&rule, dt, before, after) as u64;
        sum += env.rewards()[0];
        if went {
            gap = gap.min(gap_now(&env));
        }
    }
    (metrics(&env, 0).unwrap(), braking, sum, gap)
}

#[test]
fn both_rewards_on_a_hand_built_trial() {
    // The car must brake for the ego that turns into its lane ahead of it.
    let (b, braking, sum_b, gap) = hand_built_trial("braking", 80.0, false);
    assert_eq!(b.outcome, Outcome::Success);
    assert!(braking > 0, "the car brakes for the ego");
    assert_eq!(b.braking_steps, braking);
    assert!((b.min_distance - gap).abs() < 1e-9 && gap < 50.0, "{} vs {gap}", b.min_distance);
    assert!((b.episode_return - (1.0 - 0.1 * braking as f64)).abs() < 1e-12, "{b:?}");
    assert!((sum_b - b.episode_return).abs() < 1e-12);
    // The same trial under M: only the terminal reward, from the same minimum distance.
    let (m, _, sum_m, _) = hand_built_trial("margin", 80.0, false);
    assert_eq!((m.outcome, m.min_distance, m.braking_steps), (b.outcome, b.min_distance, b.braking_steps));
    assert_eq!(m.episode_return, 0.1 * (m.min_distance - 10.0));
    assert_eq!(sum_m, m.episode_return);
    // Far away, nobody brakes and d is capped at 50: B = 1, M = 0.1·(50 − 10) = 4.
    let (far_b, braking, _, _) = hand_built_trial("braking", 240.0, false);
    assert_eq!(
        (far_b.outcome, far_b.braking_steps, braking, far_b.episode_return),
        (Outcome::Success, 0, 0, 1.0)
    );
    let (far_m, _, _, _) = hand_built_trial("margin", 240.0, false);
    assert_eq!(far_m.min_distance, 50.0);
    assert!((far_m.episode_return - 4.0).abs() < 1e-12);
    // Close enough to hit the ego without the shield.
    let (hit, _, sum, _) = hand_built_trial("margin", 50.0, false);
    assert_eq!(
        (hit.outcome, hit.min_distance, hit.episode_return, sum),
        (Outcome::Collision, 0.0, -10.0, -10.0)
    );
    let (hit_b, braking, sum, _) = hand_built_trial("braking", 50.0, false);
    assert_eq!((hit_b.outcome, hit_b.braking_steps), (Outcome::Collision, braking));
    assert!(
        (hit_b.episode_return - (-1.0 - 0.1 * braking as f64)).abs() < 1e-12 && sum == hit_b.episode_return
    );
    // With the shield the same car delays the go instead.
    let (safe, _, _, _) = hand_built_trial("braking", 50.0, true);
    assert_eq!(safe.outcome, Outcome::Success);
    assert!(safe.time_to_go.unwrap() > 0, "{safe:?}");
}

// ---------------------------------------------------------------------------------------------
// Multi-agent.

#[test]
fn two_agents_finish_separately_and_the_episode_ends_when_both_have() {
    for name in [TWO_EGOS, FOUR_WAY] {
        let mut env = make(name, &[("traffic.density", v(0.15))]);
        assert_eq!(env.n_agents(), 2);
        let mut separate_finish = 0;
        let mut different_obs = 0;
        for seed in 0..40 {
            env.reset(seed, None).unwrap();
            assert_eq!(env.observations().len(), 320);
            assert_eq!(env.masks().len(), 8);
            if agent_obs(&env, 0)[..156] != agent_obs(&env, 1)[..156] {
                different_obs += 1;
            }
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut finished_at = [None::<u32>; 2];
            let mut k = 0u32;
            while !env.done() {
                let before = env.world.step;
                let mut actions = [0i64; 2];
                for (i, a) in actions.iter_mut().enumerate() {
                    // A finished agent may send anything, even an out-of-range action.
                    *a = if finished_at[i].is_some() { 99 } else { act(&mut rng, agent_mask(&env, i), 0.2) };
                }
                let was_on_clock = [env.on_clock(0), env.on_clock(1)];
                env.step(&actions).unwrap();
                k += 1;
                if env.world.step != before + 1 {
                    // No fast-forward with two agents, except the wait that no agent's clock
                    // covers: the agents on their clocks have finished, the others wait for a go.
                    assert!(
                        (0..2).all(|i| !was_on_clock[i] || !env.active(i)),
                        "{name} seed {seed}: ran on while an agent was on its clock"
                    );
                    assert!(env.done() || (0..2).any(|i| env.on_clock(i)), "{name} seed {seed}");
                }
                for (i, finished) in finished_at.iter_mut().enumerate() {
                    match (*finished, metrics(&env, i)) {
                        (None, Some(m)) => {
                            *finished = Some(k);
                            assert!(env.terminated()[i]);
                            assert_ne!(m.outcome, Outcome::Collision, "{name} seed {seed}: {m:?}");
                        }
                        (None, None) => {
                            assert!(!env.terminated()[i] && env.active(i));
                            assert!(agent_mask(&env, i).contains(&1), "an active agent is offered something");
                        }
                        (Some(_), None) => {
                            assert!(env.terminated()[i], "terminated stays set");
                            assert!(!env.active(i));
                            assert_eq!(env.rewards()[i], 0.0);
                        }
                        (Some(_), Some(m)) => panic!("{name}: agent {i} finished twice: {m:?}"),
                    }
                    if finished.is_some() {
                        assert_eq!(
                            agent_mask(&env, i),
                            &[0, 0, 0, 0],
                            "a finished agent's mask is all zeros"
                        );
                    }
                }
                assert_eq!(env.done(), finished_at.iter().all(|f| f.is_some()));
            }
            if finished_at[0] != finished_at[1] {
                separate_finish += 1;
            }
            assert_eq!(env.step(&[0, 0]), Err(EnvError::EpisodeOver));
        }
        assert!(separate_finish > 20, "{name}: {separate_finish}");
        assert!(different_obs > 20, "{name}: each agent has its own sensor: {different_obs}");
    }
}

/// A built-in scenario as shipped (unseen traffic included), with `overrides`.
fn built_in(name: &str, overrides: &[(&str, toml::Value)]) -> Env {
    Env::new(Scenario::load(name).unwrap().with_overrides(table(overrides)).unwrap()).unwrap()
}

/// A timed-out main-road ego leaves the road, so it does not block its lane (and the other
/// ego's trial) for the rest of the episode; a stem ego that times out stays at its stop line.
#[test]
fn a_timed_out_main_road_ego_leaves_the_road() {
    let mut env = built_in(TWO_EGOS, &[("traffic.density", v(0.1))]);
    let (stem, main) = (EgoId(0), EgoId(1));
    for seed in 0..10 {
        env.reset(seed, None).unwrap();
        let mut after = None;
        while !env.done() {
            env.step(&[0, 0]).unwrap();
            if let Some(m) = metrics(&env, 1) {
                assert_eq!(m.outcome, Outcome::Timeout);
                assert!(!env.world.on_road(main), "seed {seed}: it left");
                assert!(env.world.truth[1].min_gap == env.world.scenario.metrics.distance_cap);
                after = Some(env.world.step);
            }
            if metrics(&env, 0).is_some() {
                assert!(env.world.on_road(stem), "seed {seed}: a stem ego stays");
            }
        }
        // Nothing stops for it any more.
        let at = after.unwrap();
        for _ in 0..50 {
            env.world.step();
            assert_eq!(env.world.ego_braking[1], 0, "seed {seed}: braking for an ego that left at {at}");
        }
    }
}

/// Two egos on the main road (a custom four-way scenario): each pulls up when there is room, and
/// traffic sees each from then on, so nothing runs into either.
#[test]
fn two_main_road_egos_both_arrive_and_nothing_runs_into_them() {
    let mut text = Scenario::load(FOUR_WAY).unwrap().to_toml();
    text = text.replace("\"south-left\"", "\"east-left\"").replace("\"north-left\"", "\"west-left\"");
    let sc =
        Scenario::from_toml(&text).unwrap().with_overrides(table(&[("traffic.density", v(0.3))])).unwrap();
    assert!(sc.ego.iter().all(|e| e.route.starts_on_main_road()));
    let mut env = Env::new(sc).unwrap();
    for seed in 0..40 {
        env.reset(seed, None).unwrap();
        assert!(env.world.on_road(EgoId(0)) && env.world.on_road(EgoId(1)));
        let mut ended = 0;
        while !env.done() {
            env.step(&[0, 0]).unwrap();
            for i in 0..2 {
                if let Some(m) = metrics(&env, i) {
                    assert_eq!(m.outcome, Outcome::Timeout, "seed {seed} agent {i}");
                    ended += 1;
                }
            }
        }
        assert_eq!(ended, 2);
    }
}

/// Each agent's clock starts at the first go the scenario's own shield offers it, not at the
/// other agent's: before that its mask is wait alone, its steps are no decision steps and earn
/// nothing, and when no agent is on its clock the env runs on to the next offered go.
#[test]
fn each_agents_clock_starts_at_its_own_first_offered_go() {
    for name in [TWO_EGOS, FOUR_WAY] {
        let mut env = built_in(name, &[("traffic.density", v(0.1))]);
        let (mut started_late, mut ran_on) = (0, 0);
        for seed in 0..60 {
            env.reset(seed, None).unwrap();
            assert!((0..2).any(|i| env.on_clock(i)), "{name} seed {seed}: the trial starts at a go");
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            // Per agent: steps on its clock while waiting, plus its go.
            let mut counted = [0u32; 2];
            let mut late = [false; 2];
            while !env.done() {
                let mut actions = [0i64; 2];
                for (i, a) in actions.iter_mut().enumerate() {
                    if !env.active(i) {
                        continue;
                    }
                    let mask = agent_mask(&env, i);
                    if env.on_clock(i) {
                        if env.world.egos[i].motion == EgoMotion::Waiting {
                            counted[i] += 1;
                        }
                    } else {
                        late[i] = true;
                        assert_eq!(mask, &[1, 0, 0, 0], "{name} seed {seed}: off its clock, only wait");
                        // The clock is not started by a go sent off it: that go is replaced.
                        *a = 3;
                        continue;
                    }
                    *a = act(&mut rng, mask, 0.3);
                }
                let (before, was_on) = (env.world.step, [env.on_clock(0), env.on_clock(1)]);
                let bound = env.run_on_bound();
                assert_eq!(bound == 0, was_on.iter().zip(0..2).all(|(&on, i)| on || !env.active(i)));
                env.step(&actions).unwrap();
                assert!(env.world.step - before <= 1 + bound, "{name} seed {seed}: the server's cost bound");
                for i in 0..2 {
                    if env.active(i) && !was_on[i] {
                        assert!(env.infos()[i].replaced && env.rewards()[i] == 0.0, "{name} seed {seed}");
                    }
                    if env.on_clock(i) && !was_on[i] && env.world.egos[i].motion == EgoMotion::Waiting {
                        assert!(
                            agent_mask(&env, i)[1..].contains(&1),
                            "{name} seed {seed}: a clock starts at an offered go"
                        );
                    }
                    if let Some(m) = metrics(&env, i) {
                        assert_eq!(m.decision_steps, counted[i], "{name} seed {seed} agent {i}: {m:?}");
                        assert_ne!(m.outcome, Outcome::Collision);
                    }
                }
                ran_on += (env.world.step > before + 1) as u32;
                assert!(
                    env.done() || (0..2).any(|i| env.on_clock(i)),
                    "{name} seed {seed}: a reply with no clock"
                );
            }
            started_late += late.iter().filter(|&&l| l).count();
        }
        assert!(started_late >= 10, "{name}: {started_late} agents started after the other");
        assert!(ran_on >= 1, "{name}: the env never ran on to a later agent's first go");
    }
}

/// An ego that waits on a main-road lane is off the road through the warm-up (no traffic queues
/// behind it for a minute before its trial), pulls up when its sensor starts, and from then on
/// is a stopped leader that traffic brakes for.
#[test]
fn a_main_road_ego_is_on_the_road_only_from_when_its_sensor_starts() {
    let mut env = built_in(TWO_EGOS, &[("traffic.density", v(0.2))]);
    let main = 1;
    let (mut braked_after, mut queued) = (0u64, 0usize);
    for seed in 0..30 {
        env.world.reset(seed);
        for _ in 0..300 {
            env.world.run(1);
            assert_eq!(
                env.world.ego_braking[main], 0,
                "seed {seed}: traffic braked for an ego not yet there"
            );
        }
        env.reset(seed, None).unwrap();
        assert!(env.world.on_road(EgoId(main as u16)), "seed {seed}: it has arrived");
        let fp = env.world.ego_footprint(EgoId(main as u16));
        let lane = env.world.road.lanes.iter().position(|l| l.occupancy(&fp).is_some()).unwrap();
        // Only the traffic of the sensors' 10 s and the start wait stands behind it.
        queued += env.world.lanes[lane].vehicles.iter().filter(|v| v.speed == 0.0).count();
        for _ in 0..100 {
            env.world.run(1);
            braked_after += env.world.ego_braking[main] as u64;
        }
    }
    assert!(braked_after > 0, "once it is there, traffic brakes for it");
    assert!(queued < 60, "{queued} vehicles standing behind it over 30 trials");
}

/// In saturated flow a main-road ego never finds room to pull up; the episode then starts again
/// with the egos on the road from its first step (the traffic queues behind), and nothing
/// collides.
#[test]
fn saturated_flow_puts_a_main_road_ego_on_the_road_from_the_start() {
    let mut env = built_in(TWO_EGOS, &[("traffic.density", v(1.0)), ("time.max_start_wait", v(60.0))]);
    let main = EgoId(1);
    for seed in 0..5 {
        env.reset(seed, None).unwrap();
        assert!(env.world.on_road(main), "seed {seed}");
        // It has stood there since the first step: the traffic queued behind it is long.
        let fp = env.world.ego_footprint(main);
        let lane = env.world.road.lanes.iter().position(|l| l.occupancy(&fp).is_some()).unwrap();
        let standing = env.world.lanes[lane].vehicles.iter().filter(|v| v.speed == 0.0).count();
        assert!(standing >= 20, "seed {seed}: {standing} standing behind it");
        while !env.done() {
            env.step(&[0, 0]).unwrap();
        }
        for i in 0..2 {
            let m = metrics(&env, i).unwrap();
            assert_eq!(m.outcome, Outcome::Timeout, "seed {seed}: {m:?}");
        }
    }
}

#[test]
fn a_finished_agents_actions_are_ignored() {
    for name in [TWO_EGOS, FOUR_WAY] {
        let mk = || make(name, &[("traffic.density", v(0.1))]);
        let (mut env, mut twin) = (mk(), mk());
        let mut checked = 0;
        for seed in 0..10 {
            env.reset(seed, None).unwrap();
            twin.reset(seed, None).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let mut k = 0u64;
            while !env.done() {
                let mut a = [0i64; 2];
                let mut b = [0i64; 2];
                for i in 0..2 {
                    if env.active(i) {
                        a[i] = act(&mut rng, agent_mask(&env, i), 0.2);
                        b[i] = a[i];
                    } else {
                        a[i] = [0, 1, 2, 3, -7, 42][(k % 6) as usize];
                        b[i] = 0;
                        checked += 1;
                    }
                }
                env.step(&a).unwrap();
                twin.step(&b).unwrap();
                assert_eq!(snap(&env), snap(&twin), "{name} seed {seed}");
                k += 1;
            }
        }
        assert!(checked > 20, "{name}: {checked}");
    }
}

#[test]
fn simultaneous_goes_commit_in_agent_order() {
    // On an empty road both egos may go, but not together where their paths cross: agent 0's
    // go is taken and agent 1's is re-checked against it.
    for name in [TWO_EGOS, FOUR_WAY] {
        let mut env = make(name, &[("traffic.density", v(0.0))]);
        env.reset(1, None).unwrap();
        let go1 = (1..4).rev().find(|&a| agent_mask(&env, 1)[a] == 1).expect("agent 1 offered a go");
        assert_eq!(agent_mask(&env, 0), &[1, 1, 1, 1]);
        env.step(&[3, go1 as i64]).unwrap();
        assert!(!env.infos()[0].replaced);
        assert!(matches!(env.world.egos[0].motion, EgoMotion::Driving { .. }));
        if env.infos()[1].replaced {
            assert_eq!(env.world.egos[1].motion, EgoMotion::Waiting);
        }
        // Replaced because agent 0's committed plan makes it unsafe.
        assert!(env.infos()[1].replaced, "{name}: the crossing paths conflict");
        assert_eq!(agent_mask(&env, 1)[go1], 0, "{name}: still masked while agent 0 crosses");
        // The other order: agent 1 goes first, then agent 0 is masked by agent 1's plan.
        let mut env = make(name, &[("traffic.density", v(0.0))]);
        env.reset(1, None).unwrap();
        env.step(&[0, go1 as i64]).unwrap();
        assert!(matches!(env.world.egos[1].motion, EgoMotion::Driving { .. }));
        assert_eq!(agent_mask(&env, 0)[3], 0, "{name}: agent 1's committed plan masks agent 0's fast go");
        while !env.done() {
            let a0 = if env.active(0) { act_first_go(agent_mask(&env, 0)) } else { 0 };
            let a1 = if env.active(1) { act_first_go(agent_mask(&env, 1)) } else { 0 };
            env.step(&[a0, a1]).unwrap();
            for i in 0..2 {
                if let Some(m) = metrics(&env, i) {
                    assert_eq!(m.outcome, Outcome::Success, "{name} agent {i}");
                }
            }
        }
    }
}

/// Goes with the fastest offered profile at once; a committed agent repeats its action.
fn act_first_go(mask: &[u8]) -> i64 {
    (0..mask.len()).rev().find(|&a| mask[a] == 1).unwrap_or(0) as i64
}

#[test]
fn egos_never_collide_with_each_other_inside_the_shield() {
    for name in [TWO_EGOS, FOUR_WAY] {
        let mut env = make(name, &[("traffic.density", v(0.05))]);
        let mut trials = [0u32; 3];
        for seed in 0..150 {
            env.reset(seed, None).unwrap();
            while !env.done() {
                let a = [0, 1].map(|i| if env.active(i) { act_first_go(agent_mask(&env, i)) } else { 0 });
                env.step(&a).unwrap();
                for i in 0..2 {
                    if let Some(m) = metrics(&env, i) {
                        trials[m.outcome as usize] += 1;
                    }
                }
            }
        }
        assert_eq!(trials[1], 0, "{name}: {trials:?}");
        assert!(trials[0] > 250, "{name}: {trials:?}");
    }
}

// ---------------------------------------------------------------------------------------------
// Determinism and options.

#[test]
fn the_same_seed_gives_bit_identical_episodes() {
    for name in ALL {
        for ff in [true, false] {
            let mk = || make(name, &[("traffic.density", v(0.2)), ("env.fast_forward", v(ff))]);
            let (mut a, mut b) = (mk(), mk());
            let mut len = 0;
            for seed in 0..12 {
                let x = episode(&mut a, seed, 0.1);
                let y = episode(&mut b, seed, 0.1);
                assert_eq!(x, y, "{name} ff {ff} seed {seed}");
                len += x.len();
                // Not vacuous: the second agent's rewards and observations are included.
                assert_eq!(x[0].obs.len(), a.n_agents() * 160);
            }
            assert!(len > 100, "{name}");
            // An env reused across episodes replays an earlier seed exactly.
            let again = episode(&mut a, 3, 0.1);
            assert_eq!(again, episode(&mut mk(), 3, 0.1), "{name} ff {ff}");
        }
    }
}

#[test]
fn a_reset_forgets_the_previous_episode() {
    // Replaying a seed right after a short episode of the same seed (vehicle ids overlap, so
    // stale tracks would be picked up) starts exactly as a fresh env does.
    for name in ALL {
        let mk = || make(name, &[("traffic.density", v(0.3))]);
        let mut env = mk();
        for seed in 0..8 {
            env.reset(seed, None).unwrap();
            let mut k = 0;
            while !env.done() && k < 30 {
                let a: Vec<i64> = (0..env.n_agents()).map(|i| act_first_go(agent_mask(&env, i))).collect();
                env.step(&a).unwrap();
                k += 1;
            }
            env.reset(seed, None).unwrap();
            let mut fresh = mk();
            fresh.reset(seed, None).unwrap();
            assert_eq!(snap(&env), snap(&fresh), "{name} seed {seed}");
        }
    }
}

#[test]
fn different_seeds_give_different_episodes() {
    for name in ALL {
        let mut env = make(name, &[("traffic.density", v(0.2))]);
        let firsts: Vec<Vec<u32>> = (0..10).map(|s| episode(&mut env, s, 0.1)[0].obs.clone()).collect();
        for i in 0..firsts.len() {
            for j in i + 1..firsts.len() {
                assert_ne!(firsts[i], firsts[j], "{name}: seeds {i} and {j}");
            }
        }
    }
}

#[test]
fn per_episode_options_apply_to_that_episode_only() {
    let mut env = make(LEFT, &[("traffic.density", v(0.2))]);
    let empty = table(&[("traffic.density", v(0.0))]);
    env.reset(5, Some(&empty)).unwrap();
    assert_eq!(env.world.vehicle_count(), 0);
    assert_eq!(env.scenario().traffic.density, 0.0);
    env.step(&[0]).unwrap();
    assert_eq!(env.world.vehicle_count(), 0);
    // Without options the env's own scenario is back, exactly as a fresh env plays it.
    let plain = episode(&mut env, 5, 0.1);
    assert!(env.world.vehicle_count() > 0);
    assert_eq!(env.scenario().traffic.density, 0.2);
    assert_eq!(plain, episode(&mut make(LEFT, &[("traffic.density", v(0.2))]), 5, 0.1));
    // Options equal to creation-time overrides give the same episodes.
    let mut base = make(LEFT, &[]);
    base.reset(5, Some(&table(&[("traffic.density", v(0.2))]))).unwrap();
    let mut fresh = make(LEFT, &[("traffic.density", v(0.2))]);
    fresh.reset(5, None).unwrap();
    assert_eq!(snap(&base), snap(&fresh));
    // Reward options: z for one episode.
    let z = table(&[("reward.kind", v("margin")), ("reward.margin.timeout", v(-10.0))]);
    env.reset(6, Some(&z)).unwrap();
    while !env.done() {
        env.step(&[0]).unwrap();
    }
    assert_eq!(metrics(&env, 0).unwrap().episode_return, -10.0);
    env.reset(6, None).unwrap();
    while !env.done() {
        env.step(&[0]).unwrap();
    }
    let m = metrics(&env, 0).unwrap();
    assert!((m.episode_return - -0.1 * m.braking_steps as f64).abs() < 1e-9, "back to reward B: {m:?}");
}

#[test]
fn bad_options_are_refused_and_the_env_keeps_working() {
    let mk = || make(LEFT, &[("traffic.density", v(0.2)), ("env.fast_forward", v(false))]);
    let (mut env, mut twin) = (mk(), mk());
    env.reset(9, None).unwrap();
    twin.reset(9, None).unwrap();
    for _ in 0..3 {
        env.step(&[0]).unwrap();
        twin.step(&[0]).unwrap();
    }
    let bad = [
        table(&[("traffic.densty", v(0.1))]),
        table(&[("traffic.density", v(-1.0))]),
        table(&[("traffic.density", v("dense"))]),
        table(&[("reward.kind", v("fastest"))]),
        table(&[("observation.bins", v(10))]),
        table(&[("ego.0.go_accels", v(1.0))]),
    ];
    for options in &bad {
        let before = snap(&env);
        let err = env.reset(1, Some(options));
        assert!(matches!(err, Err(EnvError::Scenario(_))), "{options:?}: {err:?}");
        assert_eq!(snap(&env), before, "{options:?}: a refused reset changes nothing");
        // The running episode goes on as if nothing happened.
        env.step(&[0]).unwrap();
        twin.step(&[0]).unwrap();
        assert_eq!(snap(&env), snap(&twin));
    }
    // Options that would change the agents (their number or names) are refused too: the
    // spaces reported at creation would no longer hold.
    let mut two = make(TWO_EGOS, &[]);
    two.reset(1, None).unwrap();
    let before = snap(&two);
    let one_ego = Scenario::load(LEFT).unwrap().ego;
    let mut renamed = two.scenario().ego.clone();
    renamed[1].name = "other".into();
    for egos in [one_ego, renamed] {
        let options = table(&[("ego", toml::Value::try_from(&egos).unwrap())]);
        assert!(matches!(two.reset(1, Some(&options)), Err(EnvError::Scenario(_))), "{egos:?}");
        assert_eq!((two.n_agents(), snap(&two)), (2, before.clone()));
    }
    // Changing an ego's other fields per episode is fine.
    let mut slower = two.scenario().ego.clone();
    slower[0].target_speed = 6.0;
    two.reset(1, Some(&table(&[("ego", toml::Value::try_from(&slower).unwrap())]))).unwrap();
    assert_eq!(two.world.egos[0].target_speed, 6.0);
    // And the next reset is a normal one.
    env.reset(4, None).unwrap();
    twin.reset(4, None).unwrap();
    assert_eq!(snap(&env), snap(&twin));
    // The same validation at creation.
    let sc = Scenario::load(LEFT).unwrap();
    assert!(sc.with_overrides(table(&[("traffic.densty", v(0.1))])).is_err());
    assert!(sc.with_overrides(table(&[("traffic.density", v(-1.0))])).is_err());
}

// ---------------------------------------------------------------------------------------------
// No allocation per step.

#[test]
fn a_step_allocates_nothing() {
    // Waiting for 1,000 decision steps in traffic (vehicles enter, leave and are tracked).
    let mut env = make(
        LEFT,
        &[("traffic.density", v(0.3)), ("env.fast_forward", v(false)), ("time.decision_steps", v(100_000))],
    );
    env.reset(1, None).unwrap();
    for _ in 0..50 {
        env.step(&[0]).unwrap();
    }
    let (_, n) = count_allocs(|| {
        for _ in 0..1000 {
            env.step(&[0]).unwrap();
        }
    });
    assert!(env.world.vehicle_count() > 5);
    assert_eq!(n, 0, "allocations in 1,000 wait steps");

    // Whole episodes with goes, fast-forward on and off, one and two agents; resets excluded.
    for (name, ff) in [(LEFT, true), (LEFT, false), (TWO_EGOS, false), (FOUR_WAY, false)] {
        let mut env = make(name, &[("traffic.density", v(0.2)), ("env.fast_forward", v(ff))]);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut actions = vec![0i64; env.n_agents()];
        let (mut steps, mut allocs) = (0u64, 0u64);
        for seed in 0..30 {
            env.reset(seed, None).unwrap();
            while !env.done() {
                for (i, a) in actions.iter_mut().enumerate() {
                    *a = act(&mut rng, agent_mask(&env, i), 0.1);
                }
                let (r, n) = count_allocs(|| env.step(&actions));
                r.unwrap();
                allocs += n;
                steps += 1;
            }
        }
        assert!(steps > 300, "{name}");
        assert_eq!(allocs, 0, "{name} ff {ff}: allocations in {steps} steps");
    }

    // With the stress knobs and their fixes on (docs/safety.md §8.1, "Fixes"): coasting tracks
    // (false detections' too), tracks read ahead by the latency and occlusion phantoms allocate
    // nothing per step either.
    // Buildings on the stem's corners (docs/safety.md §8), so the phantoms have hidden stretches.
    let corners = toml::Value::try_from(vec![
        vec![[-100.0, -5.0], [-5.0, -5.0], [-5.0, -100.0], [-100.0, -100.0]],
        vec![[5.0, -5.0], [100.0, -5.0], [100.0, -100.0], [5.0, -100.0]],
    ])
    .unwrap();
    let mut env = make(
        LEFT,
        &[
            ("traffic.density", v(0.3)),
            ("env.fast_forward", v(false)),
            ("time.decision_steps", v(100_000)),
            ("sensing.p_detect", v(0.8)),
            ("sensing.clutter", v(2.0)),
            ("sensing.coast_steps", v(8)),
            ("sensing.latency", v(0.4)),
            ("sensing.compensate_latency", v(true)),
            ("sensing.occluders", corners),
            ("shield.occlusion_phantoms", v(true)),
        ],
    );
    env.reset(1, None).unwrap();
    for _ in 0..50 {
        env.step(&[0]).unwrap();
    }
    let (_, n) = count_allocs(|| {
        for _ in 0..1000 {
            env.step(&[0]).unwrap();
        }
    });
    assert!(env.sensors[0].tracks.iter().any(|t| t.missed > 0), "no track coasted");
    assert_eq!(n, 0, "allocations in 1,000 wait steps with the fixes on");
}

#[test]
fn counting_allocator_sees_allocations() {
    // The check above can fail: the counter does count on this thread.
    let (v, n) = count_allocs(|| vec![1u8; 100]);
    assert_eq!(v.len(), 100);
    assert!(n >= 1);
}

// ---------------------------------------------------------------------------------------------
// One clock for every margin.

/// After a finished episode on an empty road (traffic kept running), one car on `lane`, centred
/// `dist` m before the junction and approaching it at the limit, tracked for 3 s; then the next
/// episode's clock starts at once (the scenario's own shield offers a go on that scene).
fn scene_with_one_car(env: &mut Env, lane: usize, dist: f64) {
    env.reset(4, None).unwrap();
    while !env.done() {
        env.step(&[3]).unwrap();
    }
    let limit = env.scenario().road.speed_limit;
    let dir = env.world.road.lanes[lane].dir.x;
    place(env, lane, &[(-dir * (dist + 3.0 * limit), limit)]);
    for _ in 0..15 {
        env.advance();
    }
    env.next_episode(4).unwrap();
}

#[test]
fn a_wider_margin_waits_on_the_scenarios_clock_and_can_time_out() {
    let mk = |margin: f64, cap: i64| {
        make(
            LEFT,
            &[
                ("traffic.density", v(0.0)),
                ("env.traffic", v("continue")),
                ("env.fast_forward", v(false)),
                ("shield.extra_margin", v(margin)),
                ("time.decision_steps", v(cap)),
            ],
        )
    };
    // Find a hand-built scene where the scenario's shield offers the fast go and a shield
    // widened by 30 m does not.
    let mut found = None;
    'search: for lane in 0..2 {
        for dist in (10..=150).step_by(5) {
            let mut own = mk(0.0, 100);
            scene_with_one_car(&mut own, lane, dist as f64);
            let mut wide = mk(30.0, 100);
            scene_with_one_car(&mut wide, lane, dist as f64);
            if own.masks()[3] == 1 && wide.masks()[1..4] == [0, 0, 0] {
                found = Some((lane, dist as f64));
                break 'search;
            }
        }
    }
    let (lane, dist) = found.expect("a car that a 30 m wider margin must wait for");
    let mut own = mk(0.0, 100);
    scene_with_one_car(&mut own, lane, dist);
    let mut wide = mk(30.0, 100);
    let before = {
        wide.reset(4, None).unwrap();
        while !wide.done() {
            wide.step(&[3]).unwrap();
        }
        wide.world.step
    };
    scene_with_one_car(&mut wide, lane, dist);
    // The clock started on the same step for both: no wait before it for the wider margin.
    assert_eq!(wide.world.step, own.world.step);
    assert_eq!(wide.world.step, before + 15, "the next episode began without waiting");
    assert_eq!(ego_vec(&wide, 0)[2], 1.0, "the clock is full at the first observation");
    // go-when-safe with the wider margin: every wait is a decision step.
    let mut waits = 0u32;
    while wide.masks()[3] == 0 {
        wide.step(&[0]).unwrap();
        waits += 1;
        assert!(waits < 100, "the car passes within the clock");
        assert_eq!(ego_vec(&wide, 0)[2], ((100.0 - waits as f64) / 100.0) as f32);
    }
    assert!(waits >= 1);
    while !wide.done() {
        wide.step(&[3]).unwrap();
    }
    let m = metrics(&wide, 0).unwrap();
    assert_eq!(m.outcome, Outcome::Success);
    assert_eq!((m.decision_steps, m.time_to_go), (waits + 1, Some(waits)));
    // With a clock shorter than that wait, the wider margin times out; the scenario's own
    // shield goes at once on the same scene.
    let cap = waits as i64;
    let mut short = mk(30.0, cap);
    scene_with_one_car(&mut short, lane, dist);
    let mut k = 0;
    while !short.done() {
        assert_eq!(short.masks()[3], 0, "step {k}: the fast go is not offered yet");
        short.step(&[3]).unwrap();
        assert!(short.infos()[0].replaced, "an unoffered go is a wait");
        k += 1;
    }
    let m = metrics(&short, 0).unwrap();
    assert_eq!((m.outcome, m.decision_steps, m.time_to_go), (Outcome::Timeout, waits, None));
    own.step(&[3]).unwrap();
    while !own.done() {
        own.step(&[3]).unwrap();
    }
    assert_eq!(metrics(&own, 0).unwrap().time_to_go, Some(0));
}

#[test]
fn random_traffic_wider_margins_share_the_clock_and_wait_on_it() {
    // Same seeds, margins 0 and 16 m: every trial's clock starts on the same world step, and the
    // wider margin's waiting is counted (longer to the go, some timeouts).
    let mk = |m: f64| make(LEFT, &[("traffic.density", v(0.2)), ("shield.extra_margin", v(m))]);
    let (mut own, mut wide) = (mk(0.0), mk(16.0));
    let (mut to_go, mut timeouts) = ((0u64, 0u64), 0);
    for seed in 0..40 {
        own.reset(seed, None).unwrap();
        wide.reset(seed, None).unwrap();
        assert_eq!(own.world.step, wide.world.step, "seed {seed}: one clock");
        for (env, acc) in [(&mut own, &mut to_go.0), (&mut wide, &mut to_go.1)] {
            while !env.done() {
                let a = if env.masks()[3] == 1 { 3 } else { 0 };
                env.step(&[a]).unwrap();
            }
            let m = metrics(env, 0).unwrap();
            *acc += m.time_to_go.unwrap_or(m.decision_steps) as u64;
            if m.outcome == Outcome::Timeout {
                assert_eq!(m.decision_steps, 100);
            }
        }
        timeouts += (metrics(&wide, 0).unwrap().outcome == Outcome::Timeout) as u32;
    }
    assert!(to_go.1 > to_go.0, "a 16 m wider margin waits longer on the same clock: {to_go:?}");
    assert!(timeouts > 0, "and sometimes times out");
}

// ---------------------------------------------------------------------------------------------
// Braking the ego causes.

#[test]
fn braking_for_the_ego_as_a_leader_counts_as_ego_braking() {
    // The slow go turns into the lane it joins; a car placed 35 m behind the ego there, at the
    // limit, has the ego as its IDM leader and brakes for it: that braking is the ego's.
    let mut env = make(LEFT, &[("traffic.density", v(0.0)), ("env.fast_forward", v(false))]);
    env.reset(2, None).unwrap();
    assert_eq!(env.masks()[1], 1, "the slow go is offered on an empty road");
    let join = *env.world.road.paths[0].conflicts.iter().find(|c| c.joins).expect("a left turn joins a lane");
    let lane = join.lane.0 as usize;
    env.step(&[1]).unwrap();
    while env.world.egos[0].s < join.ego_exit && !env.done() {
        env.step(&[1]).unwrap();
    }
    assert!(!env.done());
    let l = &env.world.road.lanes[lane];
    let (rear, _) =
        l.occupancy(&env.world.ego_footprint(EgoId(0))).expect("the ego is on the lane it joined");
    let limit = env.scenario().road.speed_limit;
    env.world.lanes[lane].vehicles.clear();
    env.world.lanes[lane].vehicles.push(Vehicle {
        id: VehicleId(7),
        pos: rear - 35.0,
        speed: limit,
        v0: limit,
        braking: false,
    });
    let mut braked = 0u64;
    while !env.done() {
        env.step(&[1]).unwrap();
        let own = env.world.ego_braking[0] as u64;
        assert!(own <= env.world.braking as u64);
        braked += own;
    }
    let m = metrics(&env, 0).unwrap();
    assert_ne!(m.outcome, Outcome::Timeout);
    assert!(m.ego_braking_steps >= 3, "the follower brakes for the ego: {m:?}");
    assert_eq!(m.ego_braking_steps, braked, "the trial sums the per-step counts");
    assert_eq!(m.ego_braking_steps, m.braking_steps, "the only braking on the road is for the ego: {m:?}");
}

#[test]
fn braking_behind_another_car_is_not_the_egos() {
    // A queue far from the junction: the follower brakes for the car ahead of it, not for the
    // ego, so all traffic's braking counts and the ego's does not.
    let mut env = make(LEFT, &[("traffic.density", v(0.0)), ("env.fast_forward", v(false))]);
    env.reset(2, None).unwrap();
    let limit = env.scenario().road.speed_limit;
    let dir = env.world.road.lanes[0].dir.x;
    place(&mut env, 0, &[(-dir * 200.0, 0.0), (-dir * 215.0, limit)]);
    let mut all = 0u64;
    for _ in 0..10 {
        env.step(&[0]).unwrap();
        all += env.world.braking as u64;
        assert_eq!(env.world.ego_braking[0], 0);
    }
    assert!(all > 0, "the follower brakes for the stopped car ahead");
}

/// A go whose ego never reaches its target speed (finding 1 of issue 30: 1e-9 m/s with the
/// shield off) ends its trial as a timeout after `time.max_go_steps` world steps since the go:
/// fast-forwarded, within the one step that made the go; step by step, after as many steps.
/// The default bound (10,000) ends it too.
#[test]
fn a_go_that_never_clears_ends_at_max_go_steps() {
    for (ff, bound) in [(true, Some(500i64)), (false, Some(40)), (true, None)] {
        let mut o =
            vec![("shield.enabled", v(false)), ("traffic.density", v(0.0)), ("env.fast_forward", v(ff))];
        if let Some(b) = bound {
            o.push(("time.max_go_steps", v(b)));
        }
        let mut sc = scenario(LEFT, &o);
        sc.ego[0].target_speed = 1e-9;
        let mut env = Env::new(sc).unwrap();
        env.reset(3, None).unwrap();
        let before = env.world.step;
        let mut steps = 0u64;
        while !env.done() {
            env.step(&[1]).unwrap();
            steps += 1;
            assert!(steps <= 20_000, "the go never ended");
        }
        let m = metrics(&env, 0).expect("the trial ended");
        assert_eq!(m.outcome, Outcome::Timeout, "ff {ff}");
        let bound = bound.unwrap_or(10_000) as u64;
        assert_eq!(env.world.step - before, bound, "ff {ff}: world steps since the go");
        assert_eq!(steps, if ff { 1 } else { bound }, "ff {ff}: steps");
        assert_eq!(m.time_to_go, Some(0));
    }
}

/// `time.max_go_steps` is validated and named in the error.
#[test]
fn max_go_steps_out_of_range_is_refused_by_name() {
    for bad in [0i64, 2_000_000] {
        let e = Scenario::load(LEFT).unwrap().with_overrides(table(&[("time.max_go_steps", v(bad))]));
        let msg = e.unwrap_err().to_string();
        assert!(msg.contains("time.max_go_steps"), "{msg}");
    }
}
