//! `gmmdet inspect`

use std::path::PathBuf;

use gmmdet_core::Model;

#[derive(clap::Args)]
pub struct Args {
    /// Model file.
    model: PathBuf,
    /// Print the metadata as JSON instead of a summary.
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> anyhow::Result<()> {
    let model = Model::load(&a.model)?;
    let m = model.meta();
    if a.json {
        out!("{}", serde_json::to_string_pretty(m)?);
        return Ok(());
    }
    out!("model      {}", a.model.display());
    out!(
        "producer   {} (format version {})",
        m.producer,
        m.format_version
    );
    out!(
        "head       {:?}, logit dimension D = {}, {} known classes",
        m.head,
        m.dim,
        m.num_classes
    );
    let with = model.gmms().iter().filter(|g| g.is_some()).count();
    match m.components {
        Some(k) => out!("GMMs       {with} classes, k = {k} full-covariance components each"),
        None => out!("GMMs       {with} classes, k varies per class"),
    }
    match m.threshold {
        Some(t) => out!("threshold  {t:.4} (reject when max log-likelihood is below)"),
        None => out!("threshold  none (run `gmmdet calibrate`); scores only, no accept/reject"),
    }
    if let Some(f) = &m.fit {
        out!(
            "fit        iou >= {}, score >= {}, n_init {}, max_iter {}, tol {:e}, reg_covar {:e}, seed {}",
            f.iou_thresh, f.conf_thresh, f.em.n_init, f.em.max_iter, f.em.tol, f.em.reg_covar, f.em.seed
        );
    }
    if !m.selection.is_empty() {
        out!("selection  k: validation AUROC (type 0 vs 1)");
        for r in &m.selection {
            let mark = if Some(r.k) == m.components {
                "  <- chosen"
            } else {
                ""
            };
            out!("           {:>3}: {:.4}{mark}", r.k, r.val_auroc);
        }
    }
    out!(
        "\n{:>5}  {:<16} {:>4} {:>9} {:>7}  {:<12} weights",
        "class",
        "name",
        "k",
        "correct",
        "fit on",
        "fit set"
    );
    let opt = |v: Option<usize>| v.map_or("-".to_string(), |v| v.to_string());
    for (i, (c, g)) in m.classes.iter().zip(model.gmms()).enumerate() {
        let weights = g.as_ref().map_or("no GMM".to_string(), |g| {
            g.weights()
                .iter()
                .map(|w| format!("{w:.3}"))
                .collect::<Vec<_>>()
                .join(" ")
        });
        let rule = c.fit_set.map_or("-".to_string(), |r| format!("{r:?}"));
        out!(
            "{i:>5}  {:<16} {:>4} {:>9} {:>7}  {rule:<12} {weights}",
            c.name.as_deref().unwrap_or("-"),
            g.as_ref()
                .map_or("-".to_string(), |g| g.n_components().to_string()),
            opt(c.n_correct),
            opt(c.n_fit),
        );
    }
    Ok(())
}
