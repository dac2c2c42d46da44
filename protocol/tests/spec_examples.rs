//! The example messages of `docs/protocol.md` decode into the protocol types, so the normative
//! spec and the one definition of the messages cannot drift apart.
//!
//! Every fenced block tagged `msgpack-hex name=NAME type=TYPE` holds the complete hex of one
//! MessagePack message; TYPE names a type of this crate. Each block must decode into its type.
//! Replies are the server's own bytes, so re-encoding the decoded value must give them back
//! exactly (a field added to, removed from or retyped in a reply type fails here). Requests must
//! carry the `cmd` their type stands for and survive a round trip.

use junction_protocol::{
    decode, encode, Autoreset, Bare, BatchReply, Close, ErrorCode, ErrorReply, Header, Hello, HelloReply,
    Make, MakeReply, OkReply, RenderReply, RenderRequest, Reset, ScenariosReply, Step,
};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::collections::BTreeSet;
use std::fmt::Debug;

const SPEC: &str = include_str!("../../docs/protocol.md");

/// Every type the spec must show at least one example of.
const REQUIRED: &[&str] = &[
    "Hello",
    "Bare",
    "Make",
    "Reset",
    "Step",
    "Close",
    "RenderRequest",
    "HelloReply",
    "ScenariosReply",
    "MakeReply",
    "BatchReply",
    "ErrorReply",
    "OkReply",
    "RenderReply",
];

#[derive(Debug)]
struct Example {
    name: String,
    ty: String,
    line: usize,
    bytes: Vec<u8>,
}

fn hex(text: &str) -> Result<Vec<u8>, String> {
    let digits: Vec<u8> = text.bytes().filter(|b| !b.is_ascii_whitespace()).collect();
    if !digits.len().is_multiple_of(2) {
        return Err(format!("odd number of hex digits ({})", digits.len()));
    }
    digits
        .chunks(2)
        .map(|p| {
            let s = std::str::from_utf8(p).map_err(|e| e.to_string())?;
            u8::from_str_radix(s, 16).map_err(|_| format!("'{s}' is not a hex byte"))
        })
        .collect()
}

/// The `msgpack-hex` blocks of the spec, in order.
fn examples(doc: &str) -> Result<Vec<Example>, String> {
    let mut out = Vec::new();
    let mut lines = doc.lines().enumerate();
    while let Some((i, line)) = lines.next() {
        let Some(info) = line.trim_start().strip_prefix("```msgpack-hex") else { continue };
        let mut name = None;
        let mut ty = None;
        for attr in info.split_whitespace() {
            match attr.split_once('=') {
                Some(("name", v)) => name = Some(v.to_string()),
                Some(("type", v)) => ty = Some(v.to_string()),
                _ => return Err(format!("line {}: unknown attribute '{attr}'", i + 1)),
            }
        }
        let (Some(name), Some(ty)) = (name, ty) else {
            return Err(format!("line {}: a msgpack-hex block needs name=… and type=…", i + 1));
        };
        let mut body = String::new();
        let mut closed = false;
        for (_, l) in lines.by_ref() {
            if l.trim_start().starts_with("```") {
                closed = true;
                break;
            }
            body.push_str(l);
            body.push('\n');
        }
        if !closed {
            return Err(format!("line {}: block '{name}' is not closed", i + 1));
        }
        let bytes = hex(&body).map_err(|e| format!("line {}: block '{name}': {e}", i + 1))?;
        out.push(Example { name, ty, line: i + 1, bytes });
    }
    Ok(out)
}

/// A request: decodes, names the right command, and round-trips.
fn request<T>(ex: &Example, cmd: Option<&str>) -> Result<(), String>
where
    T: DeserializeOwned + Serialize + PartialEq + Debug,
{
    let value: T = decode(&ex.bytes).map_err(|e| format!("does not decode: {e}"))?;
    let header: Header = decode(&ex.bytes).map_err(|e| format!("header does not decode: {e}"))?;
    if let Some(cmd) = cmd {
        if header.cmd != cmd {
            return Err(format!("cmd is '{}', a {} has cmd '{cmd}'", header.cmd, ex.ty));
        }
    }
    let again: T = decode(&encode(&value)).map_err(|e| format!("re-encoded value does not decode: {e}"))?;
    if again != value {
        return Err(format!("round trip changed the value: {value:?} became {again:?}"));
    }
    Ok(())
}

/// A reply: decodes, and encodes back to exactly the server's bytes.
fn reply<T>(ex: &Example) -> Result<T, String>
where
    T: DeserializeOwned + Serialize,
{
    let value: T = decode(&ex.bytes).map_err(|e| format!("does not decode: {e}"))?;
    let again = encode(&value);
    if again != ex.bytes {
        return Err(format!(
            "re-encoding gives {} bytes that differ from the example's {} (first difference at byte {})",
            again.len(),
            ex.bytes.len(),
            again.iter().zip(&ex.bytes).position(|(a, b)| a != b).unwrap_or(again.len().min(ex.bytes.len()))
        ));
    }
    Ok(value)
}

fn ok_flag(ok: bool, want: bool) -> Result<(), String> {
    if ok == want {
        Ok(())
    } else {
        Err(format!("ok is {ok}, expected {want}"))
    }
}

/// The byte blocks of a batch reply agree with their shapes (§2.3 of the spec).
fn check_batch(b: &BatchReply) -> Result<(), String> {
    let [n, na, obs_len] = b.obs_shape.map(|x| x as usize);
    let [mn, mna, n_actions] = b.mask_shape.map(|x| x as usize);
    if (n, na) != (b.num_envs as usize, b.num_agents as usize) || (mn, mna) != (n, na) {
        return Err(format!(
            "shapes {:?} and {:?} disagree with num_envs/num_agents",
            b.obs_shape, b.mask_shape
        ));
    }
    let blocks = [
        ("obs", b.obs.len(), n * na * obs_len * 4),
        ("mask", b.mask.len(), n * na * n_actions),
        ("reward", b.reward.len(), n * na * 4),
        ("terminated", b.terminated.len(), n * na),
        ("truncated", b.truncated.len(), n * na),
        ("active", b.active.len(), n * na),
    ];
    for (field, got, want) in blocks {
        if got != want {
            return Err(format!("{field} has {got} bytes, its shape needs {want}"));
        }
    }
    for info in &b.infos {
        if info.env as usize >= n {
            return Err(format!("info for env {} of {n}", info.env));
        }
        if let Some(f) = &info.final_obs {
            if f.len() != na * obs_len * 4 {
                return Err(format!("final_obs has {} bytes", f.len()));
            }
        }
        if let Some(f) = &info.final_mask {
            if f.len() != na * n_actions {
                return Err(format!("final_mask has {} bytes", f.len()));
            }
        }
    }
    Ok(())
}

fn check(ex: &Example) -> Result<(), String> {
    match ex.ty.as_str() {
        "Hello" => request::<Hello>(ex, Some("hello")),
        "Bare" => request::<Bare>(ex, None),
        "Make" => request::<Make>(ex, Some("make")),
        "Reset" => request::<Reset>(ex, Some("reset")),
        "Step" => request::<Step>(ex, Some("step")),
        "Close" => request::<Close>(ex, Some("close")),
        "RenderRequest" => request::<RenderRequest>(ex, Some("render")),
        "HelloReply" => ok_flag(reply::<HelloReply>(ex)?.ok, true),
        "ScenariosReply" => ok_flag(reply::<ScenariosReply>(ex)?.ok, true),
        "MakeReply" => {
            let m = reply::<MakeReply>(ex)?;
            let fields: usize = m.spec.obs_fields.iter().map(|f| f.shape.iter().product::<usize>()).sum();
            if fields != m.spec.obs_len {
                return Err(format!("obs_fields cover {fields} elements, obs_len is {}", m.spec.obs_len));
            }
            if m.spec.n_actions != m.spec.go_accels.len() + 1 {
                return Err("n_actions is not 1 + len(go_accels)".into());
            }
            ok_flag(m.ok, true)
        }
        "BatchReply" => {
            let b = reply::<BatchReply>(ex)?;
            check_batch(&b)?;
            ok_flag(b.ok, true)
        }
        "ErrorReply" => ok_flag(reply::<ErrorReply>(ex)?.ok, false),
        "OkReply" => ok_flag(reply::<OkReply>(ex)?.ok, true),
        "RenderReply" => {
            let r = reply::<RenderReply>(ex)?;
            if r.rgb.len() != r.width as usize * r.height as usize * 3 {
                return Err(format!("rgb has {} bytes for {}×{}", r.rgb.len(), r.width, r.height));
            }
            ok_flag(r.ok, true)
        }
        other => Err(format!("type '{other}' is not a protocol type this test knows")),
    }
}

#[test]
fn spec_examples_decode_into_the_protocol_types() {
    let examples = examples(SPEC).unwrap_or_else(|e| panic!("docs/protocol.md: {e}"));
    let mut failures = Vec::new();
    let mut names = BTreeSet::new();
    for ex in &examples {
        if !names.insert(ex.name.clone()) {
            failures.push(format!("line {}: the name '{}' is used twice", ex.line, ex.name));
        }
        if let Err(e) = check(ex) {
            failures.push(format!("line {}: {} ({}): {e}", ex.line, ex.name, ex.ty));
        }
    }
    let shown: BTreeSet<&str> = examples.iter().map(|e| e.ty.as_str()).collect();
    for ty in REQUIRED {
        if !shown.contains(ty) {
            failures.push(format!("no example of {ty}"));
        }
    }
    // Requests and replies come in pairs.
    for name in &names {
        if let Some(stem) = name.strip_suffix("-request") {
            if !names.contains(&format!("{stem}-reply")) {
                failures.push(format!("{name} has no {stem}-reply"));
            }
        }
    }
    assert!(failures.is_empty(), "docs/protocol.md examples:\n  {}", failures.join("\n  "));
}

/// Every variant, listed by a match that stops compiling when a variant is added.
fn all_codes() -> Vec<ErrorCode> {
    use ErrorCode::*;
    let all = vec![
        Malformed,
        MessageTooLarge,
        UnknownCommand,
        UnsupportedVersion,
        UnknownHandle,
        UnknownScenario,
        BadScenario,
        BadOverride,
        BadAction,
        EpisodeOver,
        LimitExceeded,
        Unauthorized,
        Internal,
    ];
    for c in &all {
        match c {
            Malformed | MessageTooLarge | UnknownCommand | UnsupportedVersion | UnknownHandle
            | UnknownScenario | BadScenario | BadOverride | BadAction | EpisodeOver | LimitExceeded
            | Unauthorized | Internal => {}
        }
    }
    all
}

/// The wire name of a unit enum variant (a MessagePack str).
fn wire_name<T: Serialize>(v: &T) -> String {
    let bytes = encode(v);
    rmp_serde::from_slice::<String>(&bytes).expect("a unit variant encodes as a string")
}

#[test]
fn spec_error_table_lists_every_error_code() {
    let table: BTreeSet<String> = SPEC
        .lines()
        .filter_map(|l| l.strip_prefix("| `"))
        .filter_map(|l| l.split_once("` |").map(|(c, _)| c.to_string()))
        .collect();
    let missing: Vec<String> = all_codes().iter().map(wire_name).filter(|c| !table.contains(c)).collect();
    assert!(missing.is_empty(), "docs/protocol.md §8 has no table row for {missing:?}");
}

#[test]
fn spec_names_every_autoreset_mode() {
    for mode in [Autoreset::NextStep, Autoreset::SameStep, Autoreset::Disabled] {
        let name = wire_name(&mode);
        let heading = SPEC.lines().any(|l| l.starts_with("### 5.") && l.contains(&format!("`{name}`")));
        assert!(heading, "docs/protocol.md §5 has no section headed `{name}`");
    }
}
