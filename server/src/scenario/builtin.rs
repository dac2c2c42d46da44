//! The scenarios shipped in `scenarios/`, compiled in so the binary works from anywhere.

/// (name, TOML text) of every built-in scenario.
pub(crate) const BUILTIN: &[(&str, &str)] = &[
    ("t-junction-left", include_str!("../../../scenarios/t-junction-left.toml")),
    ("t-junction-left-paper", include_str!("../../../scenarios/t-junction-left-paper.toml")),
    ("t-junction-right", include_str!("../../../scenarios/t-junction-right.toml")),
    ("t-junction-two-egos", include_str!("../../../scenarios/t-junction-two-egos.toml")),
    ("four-way-two-egos", include_str!("../../../scenarios/four-way-two-egos.toml")),
];

/// The TOML text of the built-in scenario `name`, if there is one.
pub fn builtin(name: &str) -> Option<&'static str> {
    BUILTIN.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

/// The names of the built-in scenarios, in the order `junction scenarios` lists them.
pub fn builtin_names() -> impl Iterator<Item = &'static str> {
    BUILTIN.iter().map(|(n, _)| *n)
}
