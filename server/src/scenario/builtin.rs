//! The scenarios shipped in `scenarios/`, compiled in so the binary works from anywhere.

/// (name, TOML text) of every built-in scenario.
pub const BUILTIN: &[(&str, &str)] =
    &[("t-junction-left", include_str!("../../../scenarios/t-junction-left.toml"))];

pub fn builtin(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

pub fn builtin_names() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(n, _)| *n)
}
