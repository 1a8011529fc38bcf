//! `gmmdet-tunnel` as a process: its flags and signals on one machine, verdicts between hosts
//! made of network namespaces, and Zenoh over TLS with mutual authentication.

#[path = "../common/mod.rs"]
mod common;

mod cli;
mod hosts;
mod tls;
