//! The renderer on hand-built scenes: frame size, where things are drawn and in which colour,
//! the encoders, frames per step, and the server's `render` command.

use junction::env::Env;
use junction::render::encode::{png, GifWriter};
use junction::render::layers::{LEGEND_ORIGIN, LEGEND_PITCH, LEGEND_SIDE};
use junction::render::palette::{self, gif_palette, quantise};
use junction::render::{render, render_scene, Film, Frame, RenderError, RenderOptions, Scene, View};
use junction::scenario::Scenario;
use junction::server::handler::{Config, State};
use junction::study::play::{play_episode_with, Policy, PolicyKind};
use junction::world::geometry::Vec2;
use junction::world::road::EgoId;
use junction::world::traffic::{Vehicle, VehicleId};
use junction_protocol::{decode, encode, ErrorCode, ErrorReply, Limits, RenderReply};

/// An empty road (no traffic), the trial started: the ego waits at its stop line.
fn empty_env() -> Env {
    let sc = Scenario::load("t-junction-left").unwrap();
    let mut o = toml::Table::new();
    o.insert("traffic.density".into(), toml::Value::Float(0.0));
    // A hand-built scene: only the cars a test places, no phantom traffic beyond the range.
    o.insert("shield.unseen_speed_factor".into(), toml::Value::Float(0.0));
    let mut env = Env::new(sc.with_overrides(o).unwrap()).unwrap();
    env.reset(1, None).unwrap();
    env
}

/// Puts a vehicle whose front bumper is at `front` on `lane`, then lets the sensors see it for
/// `steps` steps (so it is tracked, and the shield judges with it).
fn add_vehicle(env: &mut Env, lane: usize, front: f64, speed: f64, steps: u32) {
    let v = Vehicle { id: VehicleId(1000 + lane as u32), pos: front, speed, v0: speed, braking: false };
    env.world.lanes[lane].vehicles.insert(0, v);
    for _ in 0..steps {
        env.advance();
    }
}

fn pixel_of(frame: &Frame, view: &View, p: Vec2) -> [u8; 3] {
    let (x, y) = view.pixel(p).expect("inside the frame");
    frame.pixel(x, y)
}

/// A point well inside footprint `k` of go plan `j`, off its centre line (where the path is
/// drawn).
fn inside_plan(env: &Env, j: usize, k: usize) -> Vec2 {
    let f = env.shield.plans[0][j].footprints()[k];
    f.centre + f.axis.left().scale(f.half_width * 0.6)
}

fn legend_pixel(frame: &Frame, ego: usize, action: usize) -> [u8; 3] {
    let x = LEGEND_ORIGIN + action as f32 * LEGEND_PITCH + LEGEND_SIDE / 2.0;
    let y = LEGEND_ORIGIN + ego as f32 * LEGEND_PITCH + LEGEND_SIDE / 2.0;
    frame.pixel(x as u32, y as u32)
}

#[test]
fn a_frame_has_the_size_asked_for() {
    let env = empty_env();
    let f = render(&env, &RenderOptions::default()).unwrap();
    assert_eq!((f.width, f.height, f.rgb.len()), (600, 400, 600 * 400 * 3));
    let small = render(&env, &RenderOptions::sized(97, 31)).unwrap();
    assert_eq!(small.rgb.len(), 97 * 31 * 3);
    assert_eq!(render(&env, &RenderOptions::sized(0, 10)), Err(RenderError::Size(0, 10)));
    assert_eq!(render(&env, &RenderOptions::sized(10, 5000)), Err(RenderError::Size(10, 5000)));
    let bad_scale = RenderOptions { scale: Some(-1.0), ..RenderOptions::default() };
    assert!(matches!(render(&env, &bad_scale), Err(RenderError::Scale(_))));
}

#[test]
fn a_fresh_env_renders_before_its_first_reset() {
    let sc = Scenario::load("four-way-two-egos").unwrap();
    let env = Env::new(sc).unwrap();
    let f = render(&env, &RenderOptions::default()).unwrap();
    let view = View::new(600, 400);
    for i in 0..2 {
        let c = env.world.ego_footprint(EgoId(i)).centre;
        assert_eq!(pixel_of(&f, &view, c), palette::EGO.to_rgb(), "ego {i}");
    }
    // Both stems of the four-way junction are asphalt.
    assert_eq!(pixel_of(&f, &view, Vec2::new(-1.2, -40.0)), palette::ASPHALT.to_rgb());
    assert_eq!(pixel_of(&f, &view, Vec2::new(-1.2, 40.0)), palette::ASPHALT.to_rgb());
}

#[test]
fn the_ego_is_drawn_where_the_transform_puts_its_centre() {
    let env = empty_env();
    let view = View::new(600, 400);
    let f = render(&env, &RenderOptions::default()).unwrap();
    let centre = env.world.ego_footprint(EgoId(0)).centre;
    // The documented transform by hand: 3 px/m, the junction centre at the image centre.
    let (x, y) = ((300.0 + centre.x * 3.0).floor() as u32, (200.0 - centre.y * 3.0).floor() as u32);
    assert_eq!(view.pixel(centre), Some((x, y)));
    assert_eq!(f.pixel(x, y), palette::EGO.to_rgb());
    // Grass off the road, asphalt on it, the junction box in the middle (without the go
    // regions, which cover the box).
    let mut scene = Scene::of(&env);
    scene.decisions = vec![None];
    let bare = render_scene(&scene, &RenderOptions::default()).unwrap();
    assert_eq!(pixel_of(&bare, &view, Vec2::new(0.0, 50.0)), palette::GRASS.to_rgb());
    assert_eq!(pixel_of(&bare, &view, Vec2::new(60.0, -1.2)), palette::ASPHALT.to_rgb());
    assert_eq!(pixel_of(&bare, &view, Vec2::new(2.8, 2.8)), palette::JUNCTION_BOX.to_rgb());
    assert_eq!(bare.pixel(x, y), palette::EGO.to_rgb());
    // A zoomed view moves the ego with the transform.
    let zoom = RenderOptions { scale: Some(12.0), ..RenderOptions::default() };
    let fz = render(&env, &zoom).unwrap();
    assert_eq!(pixel_of(&fz, &zoom.view(), centre), palette::EGO.to_rgb());
}

#[test]
fn traffic_is_drawn_at_its_true_footprint_and_its_track_is_outlined() {
    let mut env = empty_env();
    // Westbound, 40 m east of the centre: away from the ego's plans, which go west.
    let front = env.world.road.lanes[1].centre_s - 40.0;
    add_vehicle(&mut env, 1, front, 8.0, 3);
    env.world.lanes[1].vehicles[0].braking = false;
    let t = &env.world.scenario.traffic;
    let lane = &env.world.road.lanes[1];
    let v = env.world.lanes[1].vehicles[0];
    let truth = lane.vehicle_footprint(v.pos, t.length, t.width);
    assert_eq!(env.sensors[0].tracks.len(), 1, "the vehicle is tracked");
    let view = View::new(600, 400);
    let f = render(&env, &RenderOptions::default()).unwrap();
    assert_eq!(pixel_of(&f, &view, truth.centre), palette::TRAFFIC.to_rgb());
    // The track's outline is drawn around it (a few pixels at most from the true outline).
    let (cx, cy) = view.pixel(truth.centre).unwrap();
    let yellow = (cx - 12..=cx + 12)
        .flat_map(|x| (cy - 6..=cy + 6).map(move |y| (x, y)))
        .filter(|&(x, y)| {
            let [r, g, b] = f.pixel(x, y);
            r > 170 && g > 150 && b < 140
        })
        .count();
    assert!(yellow >= 6, "{yellow} track-outline pixels around the vehicle");
    // With the vehicle's brake lights on, its rear is red (zoomed in: the lights are small).
    let zoom = RenderOptions { width: 2000, scale: Some(20.0), ..RenderOptions::default() };
    let rear = truth.centre - truth.axis.scale(truth.half_length - 0.3);
    let f = render(&env, &zoom).unwrap();
    assert_eq!(pixel_of(&f, &zoom.view(), rear), palette::TRAFFIC.to_rgb());
    env.world.lanes[1].vehicles[0].braking = true;
    let fb = render(&env, &zoom).unwrap();
    assert_eq!(pixel_of(&fb, &zoom.view(), rear), palette::BRAKE_LIGHT.to_rgb());
}

#[test]
fn offered_goes_are_green_and_masked_goes_red() {
    let mut empty = empty_env();
    add_vehicle(&mut empty, 1, 0.0, 0.0, 1); // far away: nothing to fear
    let d = empty.decide(EgoId(0));
    assert!((1..d.n_actions).all(|a| d.offered(a)), "every go offered on an empty road");
    // Eastbound at the speed limit towards the ego's lane, as near as masks every go.
    let busy = (1..40)
        .map(|k| {
            let mut env = empty_env();
            let (c, v) = (env.world.road.lanes[0].centre_s, env.world.road.lanes[0].speed_limit);
            add_vehicle(&mut env, 0, c - 2.5 * k as f64, v, 3);
            env
        })
        .find(|env| {
            let d = env.decide(EgoId(0));
            d.offered(0) && (1..d.n_actions).all(|a| !d.offered(a))
        })
        .expect("some distance masks every go");

    let view = View::new(600, 400);
    let (fe, fb) = (
        render(&empty, &RenderOptions::default()).unwrap(),
        render(&busy, &RenderOptions::default()).unwrap(),
    );
    for a in 1..4 {
        assert_eq!(legend_pixel(&fe, 0, a), palette::OFFERED.to_rgb());
        assert_eq!(legend_pixel(&fb, 0, a), palette::MASKED.to_rgb());
    }
    assert_eq!(legend_pixel(&fb, 0, 0), palette::WAIT.to_rgb());
    // A point of the slowest go's region late in its plan (west, where no traffic is).
    let n = empty.shield.plans[0][0].footprints().len();
    let p = inside_plan(&empty, 0, n - 10);
    let [r, g, _] = pixel_of(&fe, &view, p);
    assert!(g > r + 15, "offered region is green: {:?}", [r, g]);
    let [r, g, _] = pixel_of(&fb, &view, p);
    assert!(r > g + 15, "masked region is red: {:?}", [r, g]);
    // Without the regions the same pixel is plain road or grass.
    let mut scene = Scene::of(&busy);
    scene.decisions = vec![None];
    let plain = render_scene(&scene, &RenderOptions::default()).unwrap();
    let [r, g, b] = pixel_of(&plain, &view, p);
    assert!(
        r.abs_diff(g) < 25 && b >= r.min(g) - 5 || [r, g, b] == palette::GRASS.to_rgb(),
        "{:?}",
        [r, g, b]
    );
    assert_eq!(legend_pixel(&plain, 0, 1), palette::INACTIVE.to_rgb());
}

#[test]
fn a_mixed_mask_is_drawn_per_action() {
    let env = empty_env();
    let mut scene = Scene::of(&env);
    let d = scene.decisions[0].as_mut().unwrap();
    d.mask[2] = false; // go 1.0 masked, 0.5 and 1.5 offered
    let f = render_scene(&scene, &RenderOptions::default()).unwrap();
    assert_eq!(legend_pixel(&f, 0, 1), palette::OFFERED.to_rgb());
    assert_eq!(legend_pixel(&f, 0, 2), palette::MASKED.to_rgb());
    assert_eq!(legend_pixel(&f, 0, 3), palette::OFFERED.to_rgb());
    // The masked go's outlines are drawn over the offered ones: some pixel along its plan is
    // red where the all-offered frame has none.
    let all = render(&env, &RenderOptions::default()).unwrap();
    let red = |fr: &Frame| fr.rgb.chunks_exact(3).filter(|p| p[0] > 180 && p[1] < 120 && p[2] < 120).count();
    assert_eq!(red(&all), 0);
    assert!(red(&f) > 50, "{} red pixels", red(&f));
}

#[test]
fn traffic_regions_are_an_optional_layer() {
    let mut env = empty_env();
    let (c, v) = (env.world.road.lanes[0].centre_s, env.world.road.lanes[0].speed_limit);
    add_vehicle(&mut env, 0, c - 60.0, v, 3);
    let plain = render(&env, &RenderOptions::default()).unwrap();
    let with = render(&env, &RenderOptions { traffic_regions: true, ..RenderOptions::default() }).unwrap();
    let orange = |fr: &Frame| fr.rgb.chunks_exact(3).filter(|p| p[0] > p[1] + 20 && p[1] > p[2] + 20).count();
    assert!(orange(&with) > orange(&plain) + 100, "{} vs {}", orange(&with), orange(&plain));
}

#[test]
fn png_and_gif_hold_the_frame() {
    let env = empty_env();
    let f = render(&env, &RenderOptions::sized(120, 80)).unwrap();
    let bytes = png(&f).unwrap();
    let back = tiny_skia::Pixmap::decode_png(&bytes).unwrap();
    assert_eq!((back.width(), back.height()), (120, 80));
    for (a, b) in back.data().chunks_exact(4).zip(f.rgb.chunks_exact(3)) {
        assert_eq!(&a[..3], b);
        assert_eq!(a[3], 255);
    }
    let mut gif_bytes = Vec::new();
    {
        let mut w = GifWriter::new(&mut gif_bytes, 120, 80, 0.2).unwrap();
        w.push(&f).unwrap();
        w.push(&f).unwrap();
        assert!(w.push(&render(&env, &RenderOptions::sized(60, 40)).unwrap()).is_err());
    }
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::Indexed);
    let mut d = opts.read_info(gif_bytes.as_slice()).unwrap();
    assert_eq!(d.global_palette().unwrap(), gif_palette().as_slice());
    let mut frames = 0;
    let want: Vec<u8> = f.rgb.chunks_exact(3).map(|p| quantise([p[0], p[1], p[2]])).collect();
    while let Some(frame) = d.read_next_frame().unwrap() {
        assert_eq!((frame.width, frame.height, frame.delay), (120, 80, 20));
        assert!(frame.buffer[..] == want[..], "the GIF holds the quantised frame");
        frames += 1;
    }
    assert_eq!(frames, 2);
}

#[test]
fn a_film_has_a_frame_per_decision_or_per_world_step() {
    let sc = Scenario::load("t-junction-left").unwrap();
    let policy = Policy { kind: PolicyKind::GoWhenSafe, go_action: 3 };
    let count = |every_step: bool| {
        let mut env = Env::new(sc.clone()).unwrap();
        let mut frames = Vec::new();
        let mut film =
            Film::new(RenderOptions::sized(60, 40), every_step, |f: &Frame| frames.push(f.clone())).unwrap();
        let (mut decisions, mut world, mut start) = (0, 0, 0);
        play_episode_with(
            &mut env,
            &policy,
            4,
            |_| {},
            |e, m| {
                film.observe(e, m);
                match m {
                    junction::env::Moment::Reset => start = e.world.step,
                    junction::env::Moment::World => world += 1,
                    junction::env::Moment::Decision { .. } => decisions += 1,
                }
            },
        )
        .unwrap();
        let n = film.finish();
        assert_eq!(n, frames.len());
        assert_eq!(world as u64, env.world.step - start, "a World moment per world step");
        (n, decisions, world)
    };
    let (n, decisions, _) = count(false);
    assert_eq!(n, decisions + 1, "the reset, then one per decision");
    let (n, _, world) = count(true);
    assert_eq!(n, world + 1, "the reset, then one per world step");
    assert!(world > decisions, "the go was fast-forwarded over several world steps");
}

fn state() -> State {
    let limits = Limits {
        max_message_bytes: 1 << 20,
        max_envs_per_handle: 8,
        max_envs_total: 16,
        max_handles_per_client: 4,
        ..Limits::default()
    };
    State::new(Config { limits, threads: 1 }).unwrap()
}

fn request<T: serde::Serialize>(s: &mut State, peer: &[u8], msg: &T) -> Vec<u8> {
    s.handle(peer, &encode(msg))
}

#[derive(serde::Serialize)]
struct Msg<'a> {
    cmd: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    handle: Option<u64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    env: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    width: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    height: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    scenario: Option<&'a str>,
    #[serde(skip_serializing_if = "Option::is_none")]
    num_envs: Option<u32>,
    id: u64,
}

fn msg(cmd: &str) -> Msg<'_> {
    Msg { cmd, handle: None, env: None, width: None, height: None, scenario: None, num_envs: None, id: 5 }
}

fn error_code(reply: &[u8]) -> ErrorCode {
    let e: ErrorReply = decode(reply).unwrap_or_else(|e| panic!("not an error reply ({e})"));
    assert!(!e.ok);
    assert_eq!(e.id, Some(5));
    e.error.code
}

#[test]
fn the_render_command_returns_a_frame_or_a_clear_error() {
    let mut s = state();
    let made: junction_protocol::MakeReply = decode(&request(
        &mut s,
        b"alice",
        &Msg { scenario: Some("t-junction-left"), num_envs: Some(2), ..msg("make") },
    ))
    .unwrap();
    let h = made.handle;
    let r: RenderReply =
        decode(&request(&mut s, b"alice", &Msg { handle: Some(h), ..msg("render") })).unwrap();
    assert!(r.ok);
    assert_eq!((r.id, r.width, r.height, r.rgb.len()), (Some(5), 600, 400, 600 * 400 * 3));
    let r: RenderReply = decode(&request(
        &mut s,
        b"alice",
        &Msg { handle: Some(h), env: Some(1), width: Some(64), height: Some(48), ..msg("render") },
    ))
    .unwrap();
    assert_eq!((r.width, r.height, r.rgb.len()), (64, 48, 64 * 48 * 3));
    let bad = |s: &mut State, peer: &[u8], m: &Msg| error_code(&request(s, peer, m));
    assert_eq!(
        bad(&mut s, b"alice", &Msg { handle: Some(h), env: Some(2), ..msg("render") }),
        ErrorCode::Malformed
    );
    assert_eq!(
        bad(&mut s, b"alice", &Msg { handle: Some(h), width: Some(0), ..msg("render") }),
        ErrorCode::Malformed
    );
    assert_eq!(
        bad(&mut s, b"alice", &Msg { handle: Some(h), height: Some(5000), ..msg("render") }),
        ErrorCode::Malformed
    );
    assert_eq!(bad(&mut s, b"alice", &msg("render")), ErrorCode::Malformed, "no handle");
    assert_eq!(
        bad(&mut s, b"alice", &Msg { handle: Some(h + 100), ..msg("render") }),
        ErrorCode::UnknownHandle
    );
    assert_eq!(bad(&mut s, b"mallory", &Msg { handle: Some(h), ..msg("render") }), ErrorCode::UnknownHandle);
    let unknown: ErrorReply = decode(&request(&mut s, b"alice", &msg("draw"))).unwrap();
    assert!(unknown.error.message.contains("render"), "{}", unknown.error.message);
}
