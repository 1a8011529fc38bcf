//! `gmmdet status` and `gmmdet reload`: ask a running `gmmdet serve` over its control service.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::Context;
use gmmdet_core::model::Head;
use gmmdet_ipc::control::{self, ReloadReply, Status};

use super::serve::QosArgs;
use super::value::finite_in;
use super::{say, ExitWith};

/// Exit code of `status` and `reload` when no scorer answers in time (0: one answered).
pub const NO_SCORER: u8 = 3;

#[derive(clap::Args)]
pub struct StatusArgs {
    /// Service name, as given to `gmmdet serve`.
    #[arg(long, default_value = "gmmdet")]
    pub service: String,
    /// One JSON object on stdout instead of the readable summary.
    #[arg(long)]
    pub json: bool,
    /// Seconds to wait for the scorer's answer, 0.01 to 3600; exit code 3 after that.
    #[arg(long, default_value_t = 2.0, value_parser = finite_in(0.01, 3600.0))]
    pub timeout: f64,
    #[command(flatten)]
    pub qos: QosArgs,
}

#[derive(clap::Args)]
pub struct ReloadArgs {
    /// Service name, as given to `gmmdet serve`.
    #[arg(long, default_value = "gmmdet")]
    pub service: String,
    /// Model file to switch to (same D and head); without it the scorer re-reads its own file.
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// One JSON object on stdout instead of the readable line.
    #[arg(long)]
    pub json: bool,
    /// Seconds to wait for the scorer's answer, 0.01 to 3600; exit code 3 after that.
    #[arg(long, default_value_t = 10.0, value_parser = finite_in(0.01, 3600.0))]
    pub timeout: f64,
    #[command(flatten)]
    pub qos: QosArgs,
}

pub fn status(a: StatusArgs) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let timeout = Duration::from_secs_f64(a.timeout);
    let answer = control::status(&a.service, &a.qos.qos(), timeout)
        .with_context(|| format!("asking {}/control", a.service))?;
    match &answer {
        Some(s) if a.json => say(&serde_json::to_string(s)?),
        Some(s) => say(&readable(s)),
        None if a.json => say(&serde_json::json!({"up": false, "service": a.service}).to_string()),
        None => say(&format!(
            "down: no scorer on {} answered within {} s",
            a.service, a.timeout
        )),
    }
    answer_code(answer.is_some())
}

pub fn reload(a: ReloadArgs) -> anyhow::Result<()> {
    gmmdet_ipc::quiet_iceoryx_logs();
    let timeout = Duration::from_secs_f64(a.timeout);
    let answer = control::reload(&a.service, &a.qos.qos(), a.model.as_deref(), timeout)
        .with_context(|| format!("asking {}/control", a.service))?;
    let Some(r) = answer else {
        say(&format!(
            "no scorer on {} answered within {} s; nothing reloaded",
            a.service, a.timeout
        ));
        return Err(ExitWith(NO_SCORER).into());
    };
    if a.json {
        say(&serde_json::to_string(&r)?);
    }
    match (r.ok, a.json) {
        (true, false) => say(&reloaded(&r)),
        (true, true) => {}
        (false, _) => anyhow::bail!(
            "reload refused: {}; still serving model {}",
            r.error.as_deref().unwrap_or("no reason given"),
            r.model_id
        ),
    }
    Ok(())
}

fn answer_code(answered: bool) -> anyhow::Result<()> {
    if answered {
        Ok(())
    } else {
        Err(ExitWith(NO_SCORER).into())
    }
}

fn reloaded(r: &ReloadReply) -> String {
    format!(
        "reloaded: {} (model {}, was {}), from verdict batch {} on, {:.1} ms",
        r.model_path.display(),
        r.model_id,
        r.previous_model_id,
        r.first_sequence.map_or("?".into(), |s| s.to_string()),
        r.took_ms
    )
}

fn readable(s: &Status) -> String {
    let totals: Vec<String> = s.totals.iter().map(|(k, v)| format!("{k} {v}")).collect();
    let lat: Vec<String> = s
        .latency_us
        .iter()
        .map(|(k, v)| format!("{k} {v:.1} us"))
        .collect();
    let shape = s.model.map_or(String::new(), |m| {
        let head = match gmmdet_ipc::schema::head_of_code(m.head) {
            Some(Head::Softmax) => "softmax".to_string(),
            Some(Head::Sigmoid) => "sigmoid".to_string(),
            None => format!("head code {}", m.head),
        };
        let threshold = m.threshold.map_or("none".into(), |t| t.to_string());
        format!(
            ", D = {}, {head}, {} classes, threshold {threshold}",
            m.logit_dim, m.num_classes
        )
    });
    format!(
        "up: {} served by pid {} for {:.0} s ({} wait{})\nmodel: {} (model {}{shape})\nconnected: {} detectors, {} subscribers\ntotals: {}\nscoring latency: {}",
        s.service,
        s.pid,
        s.uptime_s,
        s.wait,
        if s.per_class { ", per class" } else { "" },
        s.model_path.display(),
        s.model_id,
        s.detectors,
        s.subscribers,
        totals.join(", "),
        lat.join(", ")
    )
}
