//! A policy guided away from the losers (`crease policy guide`): a policy and a model fitted to
//! its preference's losers from the same start (`crease train --fit-losers`), written as one
//! checkpoint that samples with both ([`policy::DiffusionPolicy::losers`]).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use policy::checkpoint;
use policy::tch::Device;
use recorder::Catalog;

/// What `crease policy guide` composes.
#[derive(Debug, Clone)]
pub struct GuideRequest {
    /// The policy to guide (a DDPM run on the winners, usually).
    pub policy: PathBuf,
    /// The model of the same preference's losers, fitted from the policy's start.
    pub losers: PathBuf,
    /// How far each step moves away from the losers' prediction (0: the policy alone).
    pub weight: f64,
    /// The guided checkpoint's folder.
    pub out: PathBuf,
}

/// Writes the guided checkpoint and, when the policy's dataset is at hand, lists it in that
/// dataset's catalog with the policy's training data, so the window offers it.
pub fn guide(request: &GuideRequest) -> Result<()> {
    let load = |dir: &Path| {
        checkpoint::load(dir, Device::Cpu).with_context(|| format!("loading {}", dir.display()))
    };
    let (mut policy, info) = load(&request.policy)?;
    let (losers, losers_info) = load(&request.losers)?;
    for (dir, config) in [
        (&request.policy, &info.policy),
        (&request.losers, &losers_info.policy),
    ] {
        if config.diffusion.loser_guidance.is_some() {
            bail!(
                "{} is guided already: guide the policy it guides",
                dir.display()
            );
        }
    }
    if losers_info.policy != info.policy || losers_info.normalizers != info.normalizers {
        bail!(
            "{} has another configuration or normalisers than {}: fit the losers from the \
             policy's start (`crease train --fit-losers --init START`)",
            request.losers.display(),
            request.policy.display()
        );
    }
    if losers_info.training.preference != info.training.preference {
        bail!(
            "{} learnt for {:?}, {} for {:?}: guide away from the same preference's losers",
            request.losers.display(),
            losers_info.training.preference,
            request.policy.display(),
            info.training.preference
        );
    }
    policy.config.diffusion.loser_guidance = Some(request.weight);
    policy.config.validate()?;
    policy.losers = Some(losers.ema);
    checkpoint::save(&request.out, &policy, &info.training, None)?;
    list_beside(
        &request.policy,
        &request.out,
        info.training.dataset.as_deref(),
    )
}

/// Lists `guided` in the catalog that lists `policy`, with its garment and data.
fn list_beside(policy: &Path, guided: &Path, dataset: Option<&str>) -> Result<()> {
    let Some(file) = dataset
        .map(|d| Path::new(d).join(recorder::dataset::CATALOG_FILE))
        .filter(|f| f.is_file())
    else {
        return Ok(());
    };
    let catalog = Catalog::open(&file).with_context(|| format!("opening {}", file.display()))?;
    let path = std::fs::canonicalize(policy)?.display().to_string();
    let Some(row) = catalog
        .checkpoints()?
        .into_iter()
        .find(|r| r.checkpoint.path == path)
    else {
        return Ok(());
    };
    let data = catalog.checkpoint_data(row.id)?;
    crate::checkpoints::register(&catalog, guided, row.checkpoint.garment.as_deref(), &data)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::tests::{Quiet, a_winner_and_a_loser};
    use crate::train::train_dataset;
    use policy::data::Outcome;
    use policy::train::LAST;

    #[test]
    fn a_guided_checkpoint_samples_with_both_models_and_is_listed_beside_its_policy() {
        let dir = tempfile::tempdir().unwrap();
        let (winners, _) = a_winner_and_a_loser(dir.path());
        train_dataset(&winners, None, &mut Quiet).unwrap();
        let mut losers = winners.clone();
        losers.fit = Outcome::Lose;
        losers.init = Some(winners.out.join(LAST));
        losers.out = dir.path().join("losers");
        train_dataset(&losers, None, &mut Quiet).unwrap();

        let request = GuideRequest {
            policy: winners.out.join(LAST),
            losers: losers.out.join(LAST),
            weight: 1.5,
            out: dir.path().join("guided"),
        };
        guide(&request).unwrap();
        let (guided, _) = checkpoint::load(&request.out, Device::Cpu).unwrap();
        assert_eq!(guided.config.diffusion.loser_guidance, Some(1.5));
        assert_eq!(guided.config.diffusion.network_evaluations(), 20);
        let (fitted, _) = checkpoint::load(&request.losers, Device::Cpu).unwrap();
        let carried = guided.losers.as_ref().expect("the losers' model");
        let weight =
            |vs: &policy::tch::nn::VarStore| vs.variables()["model.final_conv.1.weight"].copy();
        assert!(weight(&carried.vs).equal(&weight(&fitted.ema.vs)));
        let catalog = recorder::Dataset::open(&winners.dataset).unwrap();
        let listed = std::fs::canonicalize(&request.out)
            .unwrap()
            .display()
            .to_string();
        let row = (catalog.catalog().checkpoints().unwrap().into_iter())
            .find(|r| r.checkpoint.path == listed)
            .expect("listed in the catalog");
        assert_eq!(row.checkpoint.network_evaluations, Some(20));
        assert_eq!(row.training_items, 1);

        // Guided once is enough, and its training goes through the policy it guides.
        let again = GuideRequest {
            policy: request.out.clone(),
            out: dir.path().join("twice"),
            ..request.clone()
        };
        let error = guide(&again).unwrap_err().to_string();
        assert!(error.contains("is guided already"), "{error}");
        let mut fine_tune = winners.clone();
        fine_tune.init = Some(request.out.clone());
        fine_tune.out = dir.path().join("tuned");
        let error = train_dataset(&fine_tune, None, &mut Quiet)
            .unwrap_err()
            .to_string();
        assert!(error.contains("guided away from the losers"), "{error}");
    }

    #[test]
    fn a_losers_model_of_other_shapes_is_refused_with_both_paths() {
        let dir = tempfile::tempdir().unwrap();
        let (winners, _) = a_winner_and_a_loser(dir.path());
        train_dataset(&winners, None, &mut Quiet).unwrap();
        let mut other = winners.clone();
        other.fit = Outcome::Lose;
        other.preset = "lite-lowdim".into();
        other.out = dir.path().join("other");
        train_dataset(&other, None, &mut Quiet).unwrap();
        let request = GuideRequest {
            policy: winners.out.join(LAST),
            losers: other.out.join(LAST),
            weight: 1.0,
            out: dir.path().join("guided"),
        };
        let error = guide(&request).unwrap_err().to_string();
        assert!(
            error.contains("another configuration") && error.contains("other/last"),
            "{error}"
        );
        assert!(!request.out.exists());
    }
}
