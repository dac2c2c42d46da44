//! Studies: whole episodes played offline, downstream of the env. Built-in policies and the
//! episode loop ([`play`]), and the experiments built on them. Nothing upstream imports this
//! module; the server does not either.

pub mod audit;
pub mod calibrate;
pub mod car_following;
pub mod interval;
pub mod measure;
pub mod play;
