//! Fuzzing the request path in-process: `State::handle` is the whole server
//! apart from the socket, so thousands of hostile requests run here in seconds.
//!
//! Properties, for every request: it never panics; the reply is one MessagePack map with `ok`
//! and `id`; a refused request is `{ok: false, id, error: {code, message}}` with a known code
//! (and the expected one where the request is known to be bad); a refused request changes
//! nothing (a live handle then steps bit-identically to a fresh server's); and afterwards a
//! good make → reset → step still gives exactly what a fresh `State` gives.
//!
//! Requests are built with a small MessagePack writer ([`Mp`]) so that any field can hold any
//! type; valid requests come from the `junction_protocol` types.

use junction::server::handler::{Config, State};
use junction_protocol::{
    encode, Actions, Autoreset, BatchReply, Close, ErrorBody, ErrorCode, Limits, Make, MakeReply, Reset,
    Step, Value,
};
use proptest::prelude::*;
use proptest::test_runner::{Config as RunnerConfig, TestCaseError, TestRunner};
use serde::de::IgnoredAny;
use serde::Deserialize;
use std::cell::RefCell;
use std::collections::BTreeMap;
use std::panic::{catch_unwind, AssertUnwindSafe};

// ---------------------------------------------------------------------------------------------
// A MessagePack writer that can put any type anywhere.

/// A MessagePack value; [`Mp::Handle`] is replaced by the live handle when encoded.
#[derive(Debug, Clone, PartialEq)]
enum Mp {
    Nil,
    Bool(bool),
    Int(i64),
    UInt(u64),
    F32(f32),
    F64(f64),
    Str(String),
    Bin(Vec<u8>),
    Arr(Vec<Mp>),
    Map(Vec<(Mp, Mp)>),
    Ext(i8, Vec<u8>),
    Handle,
}

fn len_prefix(out: &mut Vec<u8>, n: usize, fix: Option<(u8, usize)>, codes: [u8; 3]) {
    match fix {
        Some((base, max)) if n < max => out.push(base | n as u8),
        _ if n <= 0xff && codes[0] != 0 => out.extend([codes[0], n as u8]),
        _ if n <= 0xffff => {
            out.push(codes[1]);
            out.extend((n as u16).to_be_bytes());
        }
        _ => {
            out.push(codes[2]);
            out.extend((n as u32).to_be_bytes());
        }
    }
}

impl Mp {
    fn s(text: &str) -> Mp {
        Mp::Str(text.into())
    }

    fn write(&self, handle: u64, out: &mut Vec<u8>) {
        match self {
            Mp::Nil => out.push(0xc0),
            Mp::Bool(b) => out.push(if *b { 0xc3 } else { 0xc2 }),
            Mp::Handle => Mp::UInt(handle).write(handle, out),
            Mp::UInt(v) => match *v {
                0..=0x7f => out.push(*v as u8),
                0x80..=0xff => out.extend([0xcc, *v as u8]),
                0x100..=0xffff => {
                    out.push(0xcd);
                    out.extend((*v as u16).to_be_bytes());
                }
                0x1_0000..=0xffff_ffff => {
                    out.push(0xce);
                    out.extend((*v as u32).to_be_bytes());
                }
                _ => {
                    out.push(0xcf);
                    out.extend(v.to_be_bytes());
                }
            },
            Mp::Int(v) if *v >= 0 => Mp::UInt(*v as u64).write(handle, out),
            Mp::Int(v) => match *v {
                -32..=-1 => out.push(*v as i8 as u8),
                -128..=-33 => out.extend([0xd0, *v as i8 as u8]),
                -32768..=-129 => {
                    out.push(0xd1);
                    out.extend((*v as i16).to_be_bytes());
                }
                -2_147_483_648..=-32769 => {
                    out.push(0xd2);
                    out.extend((*v as i32).to_be_bytes());
                }
                _ => {
                    out.push(0xd3);
                    out.extend(v.to_be_bytes());
                }
            },
            Mp::F32(f) => {
                out.push(0xca);
                out.extend(f.to_be_bytes());
            }
            Mp::F64(f) => {
                out.push(0xcb);
                out.extend(f.to_be_bytes());
            }
            Mp::Str(t) => {
                len_prefix(out, t.len(), Some((0xa0, 32)), [0xd9, 0xda, 0xdb]);
                out.extend(t.as_bytes());
            }
            Mp::Bin(b) => {
                len_prefix(out, b.len(), None, [0xc4, 0xc5, 0xc6]);
                out.extend(b);
            }
            Mp::Arr(items) => {
                len_prefix(out, items.len(), Some((0x90, 16)), [0, 0xdc, 0xdd]);
                items.iter().for_each(|i| i.write(handle, out));
            }
            Mp::Map(entries) => {
                len_prefix(out, entries.len(), Some((0x80, 16)), [0, 0xde, 0xdf]);
                for (k, v) in entries {
                    k.write(handle, out);
                    v.write(handle, out);
                }
            }
            Mp::Ext(t, data) => {
                out.extend([0xc7, data.len() as u8, *t as u8]);
                out.extend(data);
            }
        }
    }

    fn bytes(&self, handle: u64) -> Vec<u8> {
        let mut out = Vec::new();
        self.write(handle, &mut out);
        out
    }

    /// This map with `key` set to `value` (added if absent).
    fn with(&self, key: &str, value: Mp) -> Mp {
        let Mp::Map(entries) = self else { panic!("not a map") };
        let mut e: Vec<(Mp, Mp)> = entries.iter().filter(|(k, _)| *k != Mp::s(key)).cloned().collect();
        e.push((Mp::s(key), value));
        Mp::Map(e)
    }

    /// This map without `key`.
    fn without(&self, key: &str) -> Mp {
        let Mp::Map(entries) = self else { panic!("not a map") };
        Mp::Map(entries.iter().filter(|(k, _)| *k != Mp::s(key)).cloned().collect())
    }
}

fn request(cmd: &str, fields: Vec<(&str, Mp)>) -> Mp {
    let mut e = vec![(Mp::s("cmd"), Mp::s(cmd)), (Mp::s("v"), Mp::UInt(1)), (Mp::s("id"), Mp::UInt(77))];
    e.extend(fields.into_iter().map(|(k, v)| (Mp::s(k), v)));
    Mp::Map(e)
}

// ---------------------------------------------------------------------------------------------
// The harness: one State, a live handle, and the reference results of a fresh State.

const PEER: &[u8] = b"fuzzer";
const OTHER: &[u8] = b"another client";
/// The good sequence: two envs (a batch), one go each (fast-forwarded to the outcome).
const ENVS: u32 = 2;
const GOOD_ACTIONS: [i64; 2] = [1, 3];

fn config() -> Config {
    Config {
        limits: Limits {
            max_message_bytes: 16 << 20,
            max_envs_per_handle: 64,
            max_envs_total: 512,
            max_handles_per_client: 16,
            ..Limits::default()
        },
        threads: 1,
    }
}

fn good_make() -> Vec<u8> {
    encode(&Make {
        cmd: "make".into(),
        v: Some(1),
        id: Some(1),
        scenario: Some("t-junction-left".into()),
        toml: None,
        overrides: Some([("density".to_string(), Value::Float(0.1))].into()),
        num_envs: ENVS,
        seed: 7,
        autoreset: Autoreset::NextStep,
    })
}

fn good_reset(handle: u64) -> Vec<u8> {
    encode(&Reset {
        cmd: "reset".into(),
        v: Some(1),
        id: Some(2),
        handle,
        seed: None,
        seeds: None,
        options: None,
        envs: None,
    })
}

fn good_step(handle: u64) -> Vec<u8> {
    encode(&Step {
        cmd: "step".into(),
        v: Some(1),
        id: Some(3),
        handle,
        actions: Actions::List(GOOD_ACTIONS.into()),
    })
}

fn good_close(handle: u64) -> Vec<u8> {
    encode(&Close { cmd: "close".into(), v: Some(1), id: Some(4), handle })
}

fn hex(b: &[u8]) -> String {
    let shown: String = b.iter().take(96).map(|x| format!("{x:02x}")).collect();
    if b.len() > 96 {
        format!("{shown}… ({} bytes)", b.len())
    } else {
        shown
    }
}

fn fail(msg: String) -> TestCaseError {
    TestCaseError::fail(msg)
}

/// What every reply must look like.
#[derive(Debug, Deserialize)]
struct Head {
    ok: bool,
    #[serde(default)]
    error: Option<ErrorBody>,
}

/// Checks the reply's shape; returns `None` for success, the error code otherwise.
fn check_reply(request: &[u8], reply: &[u8]) -> Result<Option<ErrorCode>, TestCaseError> {
    let ctx = || format!("request {}, reply {}", hex(request), hex(reply));
    if !matches!(reply.first(), Some(0x80..=0x8f | 0xde | 0xdf)) {
        return Err(fail(format!("reply is not a map: {}", ctx())));
    }
    let keys: BTreeMap<String, IgnoredAny> =
        rmp_serde::from_slice(reply).map_err(|e| fail(format!("reply does not decode ({e}): {}", ctx())))?;
    if !keys.contains_key("ok") || !keys.contains_key("id") {
        return Err(fail(format!("reply lacks ok or id: {}", ctx())));
    }
    // An unknown code fails here: ErrorCode only decodes the known ones.
    let head: Head = rmp_serde::from_slice(reply)
        .map_err(|e| fail(format!("reply head does not decode ({e}): {}", ctx())))?;
    if head.ok {
        return Ok(None);
    }
    let Some(error) = head.error else { return Err(fail(format!("error reply without error: {}", ctx()))) };
    if keys.len() != 3 || error.message.is_empty() {
        return Err(fail(format!("error reply is not {{ok, id, error}} with a message: {}", ctx())));
    }
    if error.code == ErrorCode::Internal {
        return Err(fail(format!("internal error: {}", ctx())));
    }
    Ok(Some(error.code))
}

/// A batch reply with the handle and id blanked, for comparing runs.
fn batch(reply: &[u8]) -> Result<BatchReply, TestCaseError> {
    let mut b: BatchReply =
        rmp_serde::from_slice(reply).map_err(|e| fail(format!("not a batch reply ({e}): {}", hex(reply))))?;
    b.handle = 0;
    b.id = None;
    Ok(b)
}

struct Reference {
    reset: BatchReply,
    step: BatchReply,
}

struct Harness {
    state: State,
    reference: Reference,
}

impl Harness {
    fn new() -> Self {
        let mut fresh = State::new(config()).unwrap();
        let (reset, step) = Self::good_run(&mut fresh).expect("the good sequence works on a fresh state");
        Self { state: State::new(config()).unwrap(), reference: Reference { reset, step } }
    }

    /// One request; a panic is a test failure naming the request.
    fn call(state: &mut State, peer: &[u8], payload: &[u8]) -> Result<Vec<u8>, TestCaseError> {
        catch_unwind(AssertUnwindSafe(|| state.handle(peer, payload))).map_err(|p| {
            let what = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default();
            fail(format!("PANIC ({what}) on request {}", hex(payload)))
        })
    }

    fn ok(state: &mut State, payload: &[u8]) -> Result<Vec<u8>, TestCaseError> {
        let reply = Self::call(state, PEER, payload)?;
        match check_reply(payload, &reply)? {
            None => Ok(reply),
            Some(code) => {
                Err(fail(format!("good request {} refused: {code:?} {}", hex(payload), hex(&reply))))
            }
        }
    }

    fn make_reset(state: &mut State) -> Result<(u64, BatchReply), TestCaseError> {
        let made: MakeReply =
            rmp_serde::from_slice(&Self::ok(state, &good_make())?).map_err(|e| fail(e.to_string()))?;
        let reset = batch(&Self::ok(state, &good_reset(made.handle))?)?;
        Ok((made.handle, reset))
    }

    /// make → reset → step → close.
    fn good_run(state: &mut State) -> Result<(BatchReply, BatchReply), TestCaseError> {
        let (h, reset) = Self::make_reset(state)?;
        let step = batch(&Self::ok(state, &good_step(h))?)?;
        Self::ok(state, &good_close(h))?;
        Ok((reset, step))
    }

    /// The properties for one hostile request (`payload(handle)`, sent by `peer`), whose reply
    /// code must be one of `expect` (`None` in it = success allowed; an empty slice = anything
    /// well-formed).
    fn probe(
        &mut self,
        peer: &[u8],
        payload: impl Fn(u64) -> Vec<u8>,
        expect: &[Option<ErrorCode>],
    ) -> Result<(), TestCaseError> {
        let (live, reset) = Self::make_reset(&mut self.state)?;
        if reset != self.reference.reset {
            return Err(fail("a fresh handle's reset differs from a fresh server's".into()));
        }
        let bytes = payload(live);
        let reply = Self::call(&mut self.state, peer, &bytes)?;
        let code = check_reply(&bytes, &reply)?;
        if !expect.is_empty() && !expect.contains(&code) {
            return Err(fail(format!(
                "request {}: got {code:?}, expected one of {expect:?}; reply {}",
                hex(&bytes),
                hex(&reply)
            )));
        }
        if code.is_some() {
            // Refused, so nothing changed: the live handle steps as on a fresh server.
            let step = batch(&Self::ok(&mut self.state, &good_step(live))?)?;
            if step != self.reference.step {
                return Err(fail(format!("refused request {} changed the live handle", hex(&bytes))));
            }
        }
        let (reset, step) = Self::good_run(&mut self.state)?;
        if reset != self.reference.reset || step != self.reference.step {
            return Err(fail(format!(
                "after request {} a good sequence differs from a fresh server's",
                hex(&bytes)
            )));
        }
        // Whatever the request made or left is freed for the next case.
        self.state.forget_peer(PEER);
        self.state.forget_peer(OTHER);
        if self.state.handle_count() != 0 {
            return Err(fail("handles left after forget_peer".into()));
        }
        Ok(())
    }
}

fn runner(cases: u32) -> TestRunner {
    TestRunner::new(RunnerConfig { cases, failure_persistence: None, ..RunnerConfig::default() })
}

/// Runs `cases` cases of `strategy` through `probe`.
fn fuzz<S: Strategy>(
    cases: u32,
    strategy: S,
    each: impl Fn(&mut Harness, S::Value) -> Result<(), TestCaseError>,
) where
    S::Value: std::fmt::Debug,
{
    let harness = RefCell::new(Harness::new());
    let result = runner(cases).run(&strategy, |v| each(&mut harness.borrow_mut(), v));
    if let Err(e) = result {
        panic!("{e}");
    }
}

const MALFORMED: &[Option<ErrorCode>] = &[Some(ErrorCode::Malformed)];

// ---------------------------------------------------------------------------------------------
// Strategies.

fn scalar() -> impl Strategy<Value = Mp> {
    prop_oneof![
        Just(Mp::Nil),
        any::<bool>().prop_map(Mp::Bool),
        any::<i64>().prop_map(Mp::Int),
        (-40i64..0).prop_map(Mp::Int),
        any::<u64>().prop_map(Mp::UInt),
        (0u64..300).prop_map(Mp::UInt),
        any::<f32>().prop_map(Mp::F32),
        any::<f64>().prop_map(Mp::F64),
        prop_oneof![Just(f64::NAN), Just(f64::INFINITY), Just(f64::NEG_INFINITY), Just(-0.0)]
            .prop_map(Mp::F64),
        ".{0,12}".prop_map(Mp::Str),
        proptest::collection::vec(any::<u8>(), 0..16).prop_map(Mp::Bin),
        (any::<i8>(), proptest::collection::vec(any::<u8>(), 0..8)).prop_map(|(t, d)| Mp::Ext(t, d)),
    ]
}

fn value() -> impl Strategy<Value = Mp> {
    scalar().prop_recursive(3, 24, 4, |inner| {
        prop_oneof![
            proptest::collection::vec(inner.clone(), 0..4).prop_map(Mp::Arr),
            proptest::collection::vec((".{0,6}".prop_map(Mp::Str), inner), 0..4).prop_map(Mp::Map),
        ]
    })
}

/// What a request field holds (docs/protocol.md §2.2, §3).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Kind {
    Cmd,
    Version,
    Id,
    OptStr,
    Overrides,
    U32,
    U64,
    Autoreset,
    Handle,
    OptU64,
    OptU64s,
    OptU32s,
    Actions,
    OptU32,
}

fn is_uint(v: &Mp, max: u64) -> bool {
    match v {
        Mp::UInt(u) => *u <= max,
        Mp::Int(i) => *i >= 0 && (*i as u64) <= max,
        _ => false,
    }
}

/// Bytes that are valid UTF-8: serde reads a `bin` as a string when they are (a leniency of
/// rmp-serde, kept out of the wrong-type cases; see `bin_for_str_is_accepted`).
fn utf8_bin(v: &Mp) -> bool {
    matches!(v, Mp::Bin(b) if std::str::from_utf8(b).is_ok())
}

/// Whether a value has a type the field accepts (its range and meaning may still be wrong).
fn type_ok(kind: Kind, v: &Mp) -> bool {
    let u32_max = u32::MAX as u64;
    match kind {
        Kind::Cmd => matches!(v, Mp::Str(_)) || utf8_bin(v),
        Kind::Version | Kind::OptU32 => *v == Mp::Nil || is_uint(v, u32_max),
        Kind::Id | Kind::OptU64 => *v == Mp::Nil || is_uint(v, u64::MAX),
        Kind::OptStr => matches!(v, Mp::Nil | Mp::Str(_)) || utf8_bin(v),
        // Only values that are certainly no override map (a map's entries are probed apart).
        Kind::Overrides => matches!(v, Mp::Nil | Mp::Map(_)) || matches!(v, Mp::Arr(a) if a.is_empty()),
        Kind::U32 => is_uint(v, u32_max),
        Kind::U64 | Kind::Handle => is_uint(v, u64::MAX),
        Kind::Autoreset => matches!(v, Mp::Str(_)) || utf8_bin(v),
        Kind::OptU64s => {
            *v == Mp::Nil || matches!(v, Mp::Arr(a) if a.iter().all(|x| is_uint(x, u64::MAX))) || utf8_bin(v)
        }
        Kind::OptU32s => {
            *v == Mp::Nil || matches!(v, Mp::Arr(a) if a.iter().all(|x| is_uint(x, u32_max))) || utf8_bin(v)
        }
        // bin, a str (read as bytes), or a list of numbers: integers for a discrete handle, and
        // any numbers as the continuous variant's actions (which a discrete handle refuses as
        // bad_action, not malformed).
        Kind::Actions => {
            matches!(v, Mp::Bin(_) | Mp::Str(_))
                || matches!(v, Mp::Arr(a) if a.iter().all(|x| matches!(x, Mp::Int(_) | Mp::UInt(_) | Mp::F32(_) | Mp::F64(_))))
        }
    }
}

/// Every command with its fields, and a valid request of it (handles are the live handle).
/// A command: its name, a valid request, and its fields.
struct Command {
    name: &'static str,
    base: Mp,
    fields: Vec<(&'static str, Kind)>,
}

fn commands() -> Vec<Command> {
    use Kind::*;
    let common = [("cmd", Cmd), ("v", Version), ("id", Id)];
    let with = |extra: &[(&'static str, Kind)]| common.iter().chain(extra).copied().collect::<Vec<_>>();
    let c = |name, base, fields| Command { name, base, fields };
    vec![
        c("hello", request("hello", vec![]), with(&[("token", OptStr), ("client", OptStr)])),
        c("scenarios", request("scenarios", vec![]), with(&[])),
        c(
            "make",
            request("make", vec![("scenario", Mp::s("t-junction-left")), ("num_envs", Mp::UInt(1))]),
            with(&[
                ("scenario", OptStr),
                ("toml", OptStr),
                ("overrides", Overrides),
                ("num_envs", U32),
                ("seed", U64),
                ("autoreset", Autoreset),
            ]),
        ),
        c(
            "reset",
            request("reset", vec![("handle", Mp::Handle)]),
            with(&[
                ("handle", Handle),
                ("seed", OptU64),
                ("seeds", OptU64s),
                ("options", Overrides),
                ("envs", OptU32s),
            ]),
        ),
        c(
            "step",
            request(
                "step",
                vec![("handle", Mp::Handle), ("actions", Mp::Arr(vec![Mp::UInt(0), Mp::UInt(0)]))],
            ),
            with(&[("handle", Handle), ("actions", Actions)]),
        ),
        c("close", request("close", vec![("handle", Mp::Handle)]), with(&[("handle", Handle)])),
        c(
            "render",
            request(
                "render",
                vec![("handle", Mp::Handle), ("width", Mp::UInt(16)), ("height", Mp::UInt(16))],
            ),
            with(&[("handle", Handle), ("env", U32), ("width", OptU32), ("height", OptU32)]),
        ),
    ]
}

// ---------------------------------------------------------------------------------------------
// The fuzz tests.

/// Random bytes, and random bytes behind a map marker (past the first check).
#[test]
fn random_bytes_never_panic() {
    let bytes = prop_oneof![
        proptest::collection::vec(any::<u8>(), 0..256),
        (0x80u8..=0x8f, proptest::collection::vec(any::<u8>(), 0..256)).prop_map(|(m, mut b)| {
            b.insert(0, m);
            b
        }),
    ];
    fuzz(600, bytes, |h, b| h.probe(PEER, |_| b.clone(), &[]));
}

#[derive(Debug, Clone)]
enum Mutation {
    /// Keep only the first `fraction` of the bytes.
    Truncate(f64),
    /// XOR the byte at `fraction` of the length.
    Flip(f64, u8),
    /// Insert a byte at `fraction` of the length.
    Insert(f64, u8),
    /// Append junk after the map.
    Append(Vec<u8>),
}

fn mutate(mut b: Vec<u8>, ops: &[Mutation]) -> Vec<u8> {
    for op in ops {
        let at = |f: f64, len: usize| ((f * len as f64) as usize).min(len.saturating_sub(1));
        match op {
            Mutation::Truncate(f) => b.truncate((f * b.len() as f64) as usize),
            Mutation::Flip(f, x) if !b.is_empty() => {
                let i = at(*f, b.len());
                b[i] ^= x.max(&1);
            }
            Mutation::Insert(f, x) => {
                let i = at(*f, b.len() + 1);
                b.insert(i, *x);
            }
            Mutation::Append(junk) => b.extend(junk),
            Mutation::Flip(..) => {}
        }
    }
    b
}

/// Valid requests of every command, encoded by the protocol types, then truncated, flipped,
/// grown and followed by junk.
#[test]
fn mutated_valid_requests_never_panic() {
    let bases: Vec<Mp> = commands().into_iter().map(|c| c.base).collect();
    let protocol_made: Vec<fn(u64) -> Vec<u8>> = vec![|_| good_make(), good_reset, good_step, good_close];
    let op = prop_oneof![
        (0.0..1.0f64).prop_map(Mutation::Truncate),
        (0.0..1.0f64, any::<u8>()).prop_map(|(f, x)| Mutation::Flip(f, x)),
        (0.0..1.0f64, any::<u8>()).prop_map(|(f, x)| Mutation::Insert(f, x)),
        proptest::collection::vec(any::<u8>(), 1..8).prop_map(Mutation::Append),
    ];
    let base = prop_oneof![
        (0..bases.len()).prop_map(|i| (Some(i), None)),
        (0..protocol_made.len()).prop_map(|i| (None, Some(i))),
    ];
    let strategy = (base, proptest::collection::vec(op, 1..4));
    fuzz(900, strategy, |h, ((mp, pm), ops)| {
        let payload = |handle: u64| {
            let b = match (mp, pm) {
                (Some(i), _) => bases[i].bytes(handle),
                (_, Some(i)) => protocol_made[i](handle),
                _ => unreachable!(),
            };
            mutate(b, &ops)
        };
        // Truncated or with junk appended: certainly refused.
        let refused = matches!(ops[..], [Mutation::Truncate(_) | Mutation::Append(_)]);
        if refused {
            h.probe(PEER, payload, MALFORMED)
        } else {
            h.probe(PEER, payload, &[])
        }
    });
}

/// Every field of every command, given a value of a type it does not take: `malformed`.
#[test]
fn wrong_types_in_every_field_are_malformed() {
    for Command { name: cmd, base, fields } in commands() {
        for (field, kind) in fields {
            let wrong = value().prop_filter("a wrong type", move |v| !type_ok(kind, v));
            let base = base.clone();
            fuzz(24, wrong, |h, v| {
                let m = base.with(field, v.clone());
                h.probe(PEER, |handle| m.bytes(handle), MALFORMED)
                    .map_err(|e| fail(format!("{cmd}.{field} = {v:?}: {e}")))
            });
        }
    }
}

/// Unknown fields, missing required fields, and a request that is an array.
#[test]
fn unknown_and_missing_fields_are_malformed() {
    for Command { name: cmd, base, fields } in commands() {
        let names: Vec<&str> = fields.iter().map(|f| f.0).collect();
        let extra =
            ("[a-z_]{1,12}", value()).prop_filter("not a field", move |(k, _)| !names.contains(&k.as_str()));
        let b = base.clone();
        fuzz(16, extra, |h, (k, v)| {
            let m = b.with(&k, v);
            h.probe(PEER, |handle| m.bytes(handle), MALFORMED)
        });
        let mut h = Harness::new();
        let required: &[&str] = match cmd {
            "reset" | "close" | "render" => &["cmd", "handle"],
            "step" => &["cmd", "handle", "actions"],
            _ => &["cmd"],
        };
        for field in required {
            let m = base.without(field);
            h.probe(PEER, |handle| m.bytes(handle), MALFORMED).unwrap();
        }
        let Mp::Map(entries) = &base else { unreachable!() };
        let arr = Mp::Arr(entries.iter().map(|(_, v)| v.clone()).collect());
        h.probe(PEER, |handle| arr.bytes(handle), MALFORMED).unwrap();
    }
}

/// Every dotted key of a built-in scenario (so overrides reach every field), plus the aliases.
fn scenario_keys() -> Vec<String> {
    fn walk(prefix: &str, t: &toml::Table, out: &mut Vec<String>) {
        for (k, v) in t {
            let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
            match v {
                toml::Value::Table(sub) => walk(&key, sub, out),
                _ => out.push(key),
            }
        }
    }
    let mut keys = Vec::new();
    for name in ["t-junction-left", "t-junction-two-egos"] {
        let text = junction::scenario::builtin(name).unwrap();
        walk("", &text.parse::<toml::Table>().unwrap(), &mut keys);
    }
    keys.extend(["density", "reward", "z", "margin", "no.such.key", "traffic", ""].map(String::from));
    keys.sort();
    keys.dedup();
    keys
}

/// Hostile override values: NaN, ±inf, negative, huge, wrong scalar types, lists.
fn nasty_value() -> impl Strategy<Value = Mp> {
    let scalars = prop_oneof![
        prop_oneof![
            Just(f64::NAN),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            Just(-1.0),
            Just(0.0),
            Just(-0.0),
            Just(1e308),
            Just(-1e308),
            Just(0.5),
            Just(f64::MIN_POSITIVE),
        ]
        .prop_map(Mp::F64),
        prop_oneof![Just(i64::MIN), Just(i64::MAX), Just(-1), Just(0), Just(1), Just(3), Just(100_000)]
            .prop_map(Mp::Int),
        Just(Mp::UInt(u64::MAX)),
        any::<bool>().prop_map(Mp::Bool),
        prop_oneof![Just("".to_string()), Just("x".repeat(300)), ".{0,8}".prop_map(|s| s)].prop_map(Mp::Str),
    ];
    prop_oneof![
        4 => scalars.clone(),
        1 => proptest::collection::vec(scalars, 0..4).prop_map(Mp::Arr),
    ]
}

/// Known sizes and timing hazards kept out of the random overrides: they are findings with
/// regression tests of their own (`tiny_traffic_length_*`, `tiny_time_step_*`).
fn hazardous(key: &str, v: &Mp) -> bool {
    let tiny = |v: &Mp| matches!(v, Mp::F64(f) if *f > 0.0 && *f < 1e-3);
    let lengthy = ["traffic.length", "traffic.idm.min_gap", "time.dt", "traffic.idm.stepping"];
    lengthy.contains(&key) && (tiny(v) || matches!(v, Mp::Arr(_)))
}

fn overrides() -> impl Strategy<Value = Vec<(String, Mp)>> {
    let keys = scenario_keys();
    let entry = (proptest::sample::select(keys), nasty_value())
        .prop_filter("hazards have their own tests", |(k, v)| !hazardous(k, v));
    proptest::collection::vec(entry, 1..4)
}

fn overrides_map(entries: &[(String, Mp)]) -> Mp {
    Mp::Map(entries.iter().map(|(k, v)| (Mp::Str(k.clone()), v.clone())).collect())
}

/// `make` overrides and `reset` options with hostile values: accepted, or `bad_override`;
/// what is accepted is reset and stepped too.
#[test]
fn hostile_overrides_are_bad_override_or_work() {
    let accept = &[None, Some(ErrorCode::BadOverride)];
    fuzz(300, overrides(), |h, entries| {
        let make = request(
            "make",
            vec![
                ("scenario", Mp::s("t-junction-left")),
                ("num_envs", Mp::UInt(2)),
                ("overrides", overrides_map(&entries)),
            ],
        );
        h.probe(PEER, |_| make.bytes(0), accept)?;
        // If it was accepted, the envs must also reset and step.
        let reply = Harness::call(&mut h.state, PEER, &make.bytes(0))?;
        if check_reply(&make.bytes(0), &reply)?.is_none() {
            let made: MakeReply = rmp_serde::from_slice(&reply).map_err(|e| fail(e.to_string()))?;
            let r = Harness::call(&mut h.state, PEER, &good_reset(made.handle))?;
            check_reply(&good_reset(made.handle), &r)?;
            let na = made.spec.agents.len() * 2;
            for a in [0i64, 1, 2] {
                let s = encode(&Step {
                    cmd: "step".into(),
                    v: None,
                    id: None,
                    handle: made.handle,
                    actions: Actions::List(vec![a; na]),
                });
                let r = Harness::call(&mut h.state, PEER, &s)?;
                check_reply(&s, &r)?;
            }
            h.state.forget_peer(PEER);
        }
        let options = request("reset", vec![("handle", Mp::Handle), ("options", overrides_map(&entries))]);
        h.probe(PEER, |handle| options.bytes(handle), accept)
    });
}

/// Right types, wrong values: every command's ranges and consistency rules, with extremes.
#[test]
fn extreme_values_get_the_right_error() {
    use ErrorCode::*;
    let u64max = Mp::UInt(u64::MAX);
    let h = Mp::Handle;
    let make = |f: Vec<(&str, Mp)>| {
        let mut all = vec![("scenario", Mp::s("t-junction-left"))];
        all.extend(f);
        request("make", all)
    };
    let reset = |f: Vec<(&str, Mp)>| {
        let mut all = vec![("handle", Mp::Handle)];
        all.extend(f);
        request("reset", all)
    };
    let step = |actions: Mp| request("step", vec![("handle", Mp::Handle), ("actions", actions)]);
    let ints = |v: &[i64]| Mp::Arr(v.iter().map(|&x| Mp::Int(x)).collect());
    let i32s = |v: &[i32]| Mp::Bin(v.iter().flat_map(|x| x.to_le_bytes()).collect());
    let cases: Vec<(Mp, Vec<Option<ErrorCode>>)> = vec![
        (make(vec![("num_envs", Mp::UInt(0))]), vec![Some(Malformed)]),
        (make(vec![("num_envs", Mp::UInt(u32::MAX as u64))]), vec![Some(LimitExceeded)]),
        (make(vec![("num_envs", Mp::UInt(65))]), vec![Some(LimitExceeded)]),
        (make(vec![("num_envs", Mp::UInt(1 << 32))]), vec![Some(Malformed)]),
        (make(vec![("seed", u64max.clone()), ("num_envs", Mp::UInt(3))]), vec![None]),
        (make(vec![("seed", Mp::Int(-1))]), vec![Some(Malformed)]),
        (make(vec![("autoreset", Mp::s("sometimes"))]), vec![Some(Malformed)]),
        (make(vec![("autoreset", Mp::Nil)]), vec![Some(Malformed)]),
        (make(vec![("num_envs", Mp::Nil)]), vec![Some(Malformed)]),
        (make(vec![("toml", Mp::s("name = 'x'"))]), vec![Some(Malformed)]),
        (request("make", vec![]), vec![Some(Malformed)]),
        (request("make", vec![("scenario", Mp::s(""))]), vec![Some(UnknownScenario)]),
        (request("make", vec![("scenario", Mp::s("../../etc/passwd"))]), vec![Some(UnknownScenario)]),
        (request("make", vec![("scenario", Mp::s("t-junction-left\0"))]), vec![Some(UnknownScenario)]),
        (request("make", vec![("toml", Mp::s(""))]), vec![Some(BadScenario)]),
        (
            request("make", vec![("toml", Mp::s("extends = 'nope'"))]),
            vec![Some(UnknownScenario), Some(BadScenario)],
        ),
        (
            request("make", vec![("toml", Mp::s("extends = 't-junction-left'\n[time]\ndt = nan"))]),
            vec![Some(BadScenario)],
        ),
        (
            request("make", vec![("toml", Mp::s("extends = 't-junction-left'\n[time]\ndt = inf"))]),
            vec![Some(BadScenario)],
        ),
        (
            request("make", vec![("toml", Mp::s("extends = 't-junction-left'\n[traffic]\ndensity = -inf"))]),
            vec![Some(BadScenario)],
        ),
        (
            request("make", vec![("toml", Mp::s("extends = 't-junction-left'\n[[ego]]"))]),
            vec![Some(BadScenario)],
        ),
        (request("make", vec![("toml", Mp::s("[[[["))]), vec![Some(BadScenario)]),
        (
            make(vec![("overrides", Mp::Map(vec![(Mp::s("density"), Mp::Map(vec![]))]))]),
            vec![Some(Malformed)],
        ),
        (make(vec![("overrides", Mp::Map(vec![(Mp::s("density"), Mp::Nil)]))]), vec![Some(Malformed)]),
        (make(vec![("overrides", Mp::Map(vec![(Mp::UInt(1), Mp::F64(0.1))]))]), vec![Some(Malformed)]),
        (reset(vec![("seed", u64max.clone())]), vec![None]),
        (reset(vec![("seeds", Mp::Arr(vec![u64max.clone(), Mp::UInt(0)]))]), vec![None]),
        (reset(vec![("seeds", Mp::Arr(vec![u64max.clone()]))]), vec![Some(Malformed)]),
        (reset(vec![("seeds", Mp::Arr(vec![]))]), vec![Some(Malformed)]),
        (
            reset(vec![("seed", Mp::UInt(1)), ("seeds", Mp::Arr(vec![Mp::UInt(1), Mp::UInt(2)]))]),
            vec![Some(Malformed)],
        ),
        (reset(vec![("envs", Mp::Arr(vec![Mp::UInt(2)]))]), vec![Some(Malformed)]),
        (reset(vec![("envs", Mp::Arr(vec![Mp::UInt(u32::MAX as u64)]))]), vec![Some(Malformed)]),
        (reset(vec![("envs", Mp::Arr(vec![]))]), vec![None]),
        (
            reset(vec![
                ("envs", Mp::Arr(vec![Mp::UInt(1)])),
                ("seeds", Mp::Arr(vec![Mp::UInt(1), Mp::UInt(2)])),
            ]),
            vec![Some(Malformed)],
        ),
        (
            reset(vec![("options", Mp::Map(vec![(Mp::s("observation.bins"), Mp::UInt(10))]))]),
            vec![Some(BadOverride)],
        ),
        (
            reset(vec![("options", Mp::Map(vec![(Mp::s("ego.0.go_accels"), Mp::Arr(vec![Mp::F64(1.0)]))]))]),
            vec![Some(BadOverride)],
        ),
        (
            reset(vec![("options", Mp::Map(vec![(Mp::s("density"), Mp::F64(f64::NAN))]))]),
            vec![Some(BadOverride)],
        ),
        (request("reset", vec![("handle", Mp::UInt(0))]), vec![Some(UnknownHandle)]),
        (request("reset", vec![("handle", u64max.clone())]), vec![Some(UnknownHandle)]),
        (reset(vec![("handle", Mp::UInt(0))]), vec![Some(Malformed)]), // a field given twice
        (step(ints(&[0])), vec![Some(BadAction)]),
        (step(ints(&[0, 0, 0])), vec![Some(BadAction)]),
        (step(ints(&[])), vec![Some(BadAction)]),
        (step(ints(&[-1, 0])), vec![Some(BadAction)]),
        (step(ints(&[0, 4])), vec![Some(BadAction)]),
        (step(ints(&[i64::MIN, 0])), vec![Some(BadAction)]),
        (step(ints(&[0, i64::MAX])), vec![Some(BadAction)]),
        // Numbers that are not int64 are continuous actions, which a discrete handle refuses.
        (step(Mp::Arr(vec![Mp::UInt(0), u64max.clone()])), vec![Some(BadAction)]),
        (step(Mp::Arr(vec![Mp::F64(1.0), Mp::F64(0.0)])), vec![Some(BadAction)]),
        (step(Mp::Arr(vec![Mp::F64(f64::NAN), Mp::F64(f64::INFINITY)])), vec![Some(BadAction)]),
        (step(i32s(&[i32::MIN, i32::MAX])), vec![Some(BadAction)]),
        (step(i32s(&[0, -1])), vec![Some(BadAction)]),
        (step(Mp::Bin(vec![0; 7])), vec![Some(BadAction)]),
        (step(Mp::Bin(vec![])), vec![Some(BadAction)]),
        (
            request("step", vec![("handle", u64max.clone()), ("actions", ints(&[0, 0]))]),
            vec![Some(UnknownHandle)],
        ),
        (request("close", vec![("handle", Mp::UInt(0))]), vec![Some(UnknownHandle)]),
        (request("render", vec![("handle", h.clone()), ("env", Mp::UInt(2))]), vec![Some(Malformed)]),
        (request("render", vec![("handle", h.clone()), ("width", Mp::UInt(0))]), vec![Some(Malformed)]),
        (
            request("render", vec![("handle", h.clone()), ("width", Mp::UInt(u32::MAX as u64))]),
            vec![Some(Malformed)],
        ),
        (
            request("render", vec![("handle", h.clone()), ("width", Mp::UInt(1)), ("height", Mp::UInt(1))]),
            vec![None],
        ),
        (request("hello", vec![]).with("v", Mp::UInt(0)), vec![Some(UnsupportedVersion)]),
        (request("hello", vec![]).with("v", Mp::UInt(u32::MAX as u64)), vec![Some(UnsupportedVersion)]),
        (request("hello", vec![]).with("id", u64max.clone()), vec![None]),
        (request("frob", vec![]), vec![Some(UnknownCommand)]),
        (request(&"x".repeat(100_000), vec![]), vec![Some(UnknownCommand)]),
        (request("", vec![]), vec![Some(UnknownCommand)]),
    ];
    let mut harness = Harness::new();
    for (m, expect) in &cases {
        harness.probe(PEER, |handle| m.bytes(handle), expect).unwrap();
    }
    // Another client cannot reach the live handle, whatever it sends.
    for m in [
        step(ints(&[0, 0])),
        reset(vec![]),
        request("close", vec![("handle", Mp::Handle)]),
        request("render", vec![("handle", Mp::Handle)]),
    ] {
        harness.probe(OTHER, |handle| m.bytes(handle), &[Some(UnknownHandle)]).unwrap();
    }
}

/// Huge arrays, strings, maps and nesting: refused, and nothing else changes.
#[test]
fn huge_requests_are_refused() {
    use ErrorCode::*;
    const MILLION: usize = 1_000_000;
    let step = |actions: Mp| request("step", vec![("handle", Mp::Handle), ("actions", actions)]);
    let mut nested = Mp::F64(0.1);
    for _ in 0..2_000 {
        nested = Mp::Arr(vec![nested]);
    }
    let many_keys = Mp::Map((0..100_000).map(|i| (Mp::Str(format!("k{i}")), Mp::Int(i))).collect());
    let cases: Vec<(Mp, Vec<Option<ErrorCode>>)> = vec![
        // More MessagePack values than a request may hold (docs/protocol.md §2.1).
        (step(Mp::Arr(vec![Mp::UInt(0); MILLION])), vec![Some(LimitExceeded)]),
        (step(Mp::Arr(vec![Mp::Int(i64::MIN); MILLION])), vec![Some(LimitExceeded)]),
        (step(Mp::Bin(vec![0; 4 * MILLION])), vec![Some(BadAction)]),
        (step(Mp::Bin(vec![0; 4 * MILLION + 1])), vec![Some(BadAction)]),
        (
            request(
                "reset",
                vec![("handle", Mp::Handle), ("seeds", Mp::Arr(vec![Mp::UInt(u64::MAX); MILLION]))],
            ),
            vec![Some(LimitExceeded)],
        ),
        (
            request("reset", vec![("handle", Mp::Handle), ("envs", Mp::Arr(vec![Mp::UInt(5); MILLION]))]),
            vec![Some(LimitExceeded)],
        ),
        (
            request(
                "reset",
                vec![
                    ("handle", Mp::Handle),
                    ("envs", Mp::Arr(vec![Mp::UInt(0), Mp::UInt(1)])),
                    ("seeds", Mp::Arr(vec![Mp::UInt(1); MILLION])),
                ],
            ),
            vec![Some(LimitExceeded)],
        ),
        (
            request("make", vec![("scenario", Mp::s("t-junction-left")), ("overrides", many_keys)]),
            vec![Some(LimitExceeded)],
        ),
        (request("make", vec![("scenario", Mp::Str("y".repeat(MILLION)))]), vec![Some(UnknownScenario)]),
        // Longer than an inline scenario may be (256 KiB).
        (request("make", vec![("toml", Mp::Str("#".repeat(MILLION)))]), vec![Some(LimitExceeded)]),
        (request("make", vec![("toml", Mp::Str("[a".repeat(MILLION / 2)))]), vec![Some(LimitExceeded)]),
        (request("make", vec![("toml", Mp::Str("[a".repeat(100_000)))]), vec![Some(BadScenario)]),
        (
            request(
                "make",
                vec![
                    ("scenario", Mp::s("t-junction-left")),
                    ("overrides", Mp::Map(vec![(Mp::s("z"), nested.clone())])),
                ],
            ),
            vec![Some(Malformed)],
        ),
        (request("hello", vec![("client", nested)]), vec![Some(Malformed)]),
        (request("hello", vec![("client", Mp::Str("c".repeat(4 * MILLION)))]), vec![None]),
        (request("hello", vec![("token", Mp::Bin(vec![0xff; 17 << 20]))]), vec![Some(MessageTooLarge)]),
    ];
    // The server answers on its main thread (8 MiB of stack): deep nesting must fit there.
    let worker = std::thread::Builder::new().stack_size(8 << 20).spawn(move || {
        let mut harness = Harness::new();
        for (m, expect) in &cases {
            let shown = format!("{m:?}").chars().take(120).collect::<String>();
            harness.probe(PEER, |handle| m.bytes(handle), expect).unwrap_or_else(|e| panic!("{shown}: {e}"));
        }
    });
    worker.unwrap().join().unwrap();
}

// ---------------------------------------------------------------------------------------------
// Findings: minimal reproducers. Ignored until the server is fixed (run with --ignored).

/// F1: `traffic.length` tiny and `traffic.idm.min_gap` 0 pass validation, and `World::new`
/// then reserves lane capacity for length / (length + min_gap) vehicles: 1.6e14 bytes, and the
/// allocation failure aborts the whole server (not a panic: catch_unwind cannot stop it).
#[test]
fn tiny_traffic_length_is_refused() {
    let mut h = Harness::new();
    let m = request(
        "make",
        vec![
            ("scenario", Mp::s("t-junction-left")),
            (
                "overrides",
                Mp::Map(vec![
                    (Mp::s("traffic.length"), Mp::F64(1e-10)),
                    (Mp::s("traffic.idm.min_gap"), Mp::F64(0.0)),
                ]),
            ),
        ],
    );
    h.probe(PEER, |_| m.bytes(0), &[Some(ErrorCode::BadOverride)]).unwrap();
}

/// F2: a tiny `time.dt` passes validation, and `reset` then simulates warmup / dt steps
/// (6·10¹⁰ for dt = 1e-9): one request stalls the single-threaded server for hours. A tiny
/// `traffic.idm.stepping` does the same (round(dt / stepping) IDM sub-steps per vehicle-step).
#[test]
fn tiny_time_step_is_refused() {
    let mut h = Harness::new();
    let m = request(
        "make",
        vec![
            ("scenario", Mp::s("t-junction-left")),
            ("overrides", Mp::Map(vec![(Mp::s("time.dt"), Mp::F64(1e-9))])),
        ],
    );
    h.probe(PEER, |_| m.bytes(0), &[Some(ErrorCode::BadOverride)]).unwrap();
}

/// F3: docs/protocol.md §3.5: each `envs` index "MUST be < num_envs and appear once; otherwise
/// the reply is `malformed`". Repeated indices are accepted (the env is reset once, and with
/// `seeds` the last seed given for it wins).
#[test]
fn repeated_reset_indices_are_malformed() {
    let mut h = Harness::new();
    let m = request(
        "reset",
        vec![
            ("handle", Mp::Handle),
            ("envs", Mp::Arr(vec![Mp::UInt(0), Mp::UInt(0)])),
            ("seeds", Mp::Arr(vec![Mp::UInt(5), Mp::UInt(6)])),
        ],
    );
    h.probe(PEER, |handle| m.bytes(handle), MALFORMED).unwrap();
}

/// Not a failure, a documented leniency of rmp-serde: a `bin` holding UTF-8 is read where a
/// `str` is expected (and a `str` where `bin` actions are), so these are served, not refused.
#[test]
fn bin_for_str_is_accepted() {
    let mut h = Harness::new();
    let m = request("make", vec![("scenario", Mp::Bin(b"t-junction-left".to_vec()))]);
    h.probe(PEER, |_| m.bytes(0), &[None]).unwrap();
}
