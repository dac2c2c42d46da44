//! Scenario overrides in one place: each form a user gives them in (the command line's
//! `KEY=VALUE`, the protocol's `overrides` and `options` maps) becomes a TOML table of dotted
//! keys, which [`Scenario::with_overrides`](super::Scenario::with_overrides) applies.

use junction_protocol::{Overrides, Value};

/// Short names for the overrides people sweep most (`density=0.2`, `reward=margin`, `z=-5`,
/// `margin=2`), accepted wherever dotted keys are.
pub(crate) const ALIASES: &[(&str, &str)] = &[
    ("density", "traffic.density"),
    ("reward", "reward.kind"),
    ("z", "reward.margin.timeout"),
    ("margin", "shield.extra_margin"),
];

/// The dotted key an override name stands for.
pub(crate) fn resolve_alias(key: &str) -> &str {
    ALIASES.iter().find(|(a, _)| *a == key).map_or(key, |(_, k)| k)
}

/// `KEY=VALUE` with VALUE read as a TOML value, or as a string if it is not one.
pub fn parse_override(s: &str) -> Result<(String, toml::Value), String> {
    let (k, v) = s.split_once('=').ok_or_else(|| format!("'{s}' is not KEY=VALUE"))?;
    let value = format!("v = {v}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(v.to_string()));
    Ok((resolve_alias(k.trim()).to_string(), value))
}

fn to_toml(v: &Value) -> toml::Value {
    match v {
        Value::Bool(b) => toml::Value::Boolean(*b),
        Value::Int(i) => toml::Value::Integer(*i),
        Value::Float(f) => toml::Value::Float(*f),
        Value::Str(s) => toml::Value::String(s.clone()),
        Value::List(l) => toml::Value::Array(l.iter().map(to_toml).collect()),
    }
}

/// Protocol overrides (`make`'s `overrides`, `reset`'s `options`) as a TOML table of dotted keys.
pub fn overrides_table(o: &Overrides) -> toml::Table {
    o.iter().map(|(k, v)| (k.clone(), to_toml(v))).collect()
}

/// Puts `value` at the dotted `key` of `table`, making the tables on its way.
pub(super) fn insert_dotted(table: &mut toml::Table, key: &str, value: toml::Value) {
    match key.split_once('.') {
        None => {
            table.insert(key.to_string(), value);
        }
        Some((head, rest)) => {
            let entry =
                table.entry(head.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let toml::Value::Table(t) = entry {
                insert_dotted(t, rest, value);
            }
        }
    }
}
