//! The scorer service against real processes: `gmmdet serve` with real detectors and
//! subscribers, its control service, harvest, metrics, monitor, crashes, signals, a second user.

#[path = "../common/mod.rs"]
mod common;

mod control;
mod deploy;
mod detector_progress;
mod domain;
mod event_loop;
mod examples;
mod harvest;
mod ipc_schema;
mod ipc_security;
mod metrics;
mod monitor;
mod serve;
mod serve_crash;
mod serve_field;
mod tail;
mod zero_copy;
