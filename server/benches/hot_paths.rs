//! Criterion benchmarks of the per-step hot functions: IDM step, Kalman update, shield check,
//! observation encode, the sensor's detections and track updates, and whole world / env steps and
//! an env reset (the warm-up every episode restart pays). `cargo bench -p junction --bench hot_paths`.

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use junction::env::observe::{encode, EgoFeatures, Grid};
use junction::env::Env;
use junction::scenario::IdmParams;
use junction::scenario::Scenario;
use junction::sensing::kalman::{CvModel, Kalman};
use junction::world::idm::{Idm, Leader};
use junction::world::road::EgoId;
use nalgebra::Vector2;

/// An env at density 0.1 after warm-up, the ego waiting: the state the shield checks most.
fn warm_env(density: f64) -> Env {
    let mut o = toml::Table::new();
    o.insert("traffic.density".into(), toml::Value::Float(density));
    o.insert("env.fast_forward".into(), toml::Value::Boolean(false));
    let sc = Scenario::load("t-junction-left").unwrap().with_overrides(o).unwrap();
    let mut env = Env::new(sc).unwrap();
    env.reset(3, None).unwrap();
    env
}

fn idm(c: &mut Criterion) {
    let m = Idm::new(IdmParams::default(), 0.2);
    c.bench_function("idm_step_following", |b| {
        b.iter(|| m.step(black_box(12.0), 13.4, Some(Leader { gap: black_box(25.0), speed: 11.0 }), 0.1))
    });
}

fn kalman(c: &mut Criterion) {
    let model = CvModel::new(0.2, 1.0, 0.3);
    let mut kf = Kalman::start(&model, Vector2::new(0.0, 0.0), Vector2::new(13.4, 0.0), 4.0);
    let mut x = 0.0;
    c.bench_function("kalman_predict_update", |b| {
        b.iter(|| {
            x += 2.68;
            kf.predict(&model);
            black_box(kf.update(&model, Vector2::new(x, 0.1)))
        })
    });
}

fn shield(c: &mut Criterion) {
    let env = warm_env(0.1);
    c.bench_function("shield_decide_density_0.1", |b| b.iter(|| black_box(env.decide(EgoId(0)))));
    let dense = warm_env(0.3);
    c.bench_function("shield_decide_density_0.3", |b| b.iter(|| black_box(dense.decide(EgoId(0)))));
}

fn sensor(c: &mut Criterion) {
    let env = warm_env(0.1);
    let mut s = env.sensors[0].clone();
    c.bench_function("sensor_observe_density_0.1", |b| b.iter(|| s.observe(black_box(&env.world))));
}

fn observation(c: &mut Criterion) {
    let env = warm_env(0.2);
    let sc = env.scenario();
    let g = Grid { lanes: 2, bins: 26, range: sc.sensing.range, speed_limit: sc.road.speed_limit };
    let mut out = vec![0.0f32; env.spec().obs_len];
    let mut nearest = vec![0.0; 2 * 26];
    let ego = EgoFeatures { speed: 0.0, target_speed: 8.0, progress: 0.0, steps_left: 1.0, committed: false };
    c.bench_function("observation_encode", |b| {
        b.iter(|| encode(&mut out, &mut nearest, black_box(&env.sensors[0].tracks), &g, &ego))
    });
}

fn steps(c: &mut Criterion) {
    let mut env = warm_env(0.1);
    c.bench_function("world_step_density_0.1", |b| b.iter(|| env.world.step()));
    let mut env = warm_env(0.1);
    c.bench_function("env_step_wait_density_0.1", |b| {
        b.iter(|| {
            if env.done() {
                env.reset(4, None).unwrap();
            }
            env.step(&[0]).unwrap();
        })
    });
}

fn reset(c: &mut Criterion) {
    let mut env = warm_env(0.1);
    let mut seed = 10;
    c.bench_function("env_reset_density_0.1", |b| {
        b.iter(|| {
            seed += 1;
            env.reset(seed, None).unwrap();
        })
    });
}

criterion_group!(benches, idm, kalman, shield, sensor, observation, steps, reset);
criterion_main!(benches);
