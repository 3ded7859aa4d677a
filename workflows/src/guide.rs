//! A policy guided away from the losers (`crease policy guide`): a policy and a model fitted to
//! its preference's losers from the same start (`crease train --fit-losers`), written as one
//! checkpoint that samples with both ([`policy::DiffusionPolicy::losers`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result, bail};
use policy::checkpoint;
use policy::data::Outcome;
use policy::loss::Method;
use policy::tch::Device;
use policy::train::TrainSummary;
use recorder::Catalog;

use crate::train::{TrainObserver, TrainRequest, train_dataset};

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

/// The weight a guided policy is made at unless told otherwise: the largest measured that did
/// not make the policy worse (docs/experiments.md, loser guidance on the trousers).
pub const DEFAULT_WEIGHT: f64 = 0.5;

/// The folders [`train_guided`] writes inside its run folder, beside the policy's checkpoints.
pub const LOSERS_FOLDER: &str = "losers";
pub const GUIDED_FOLDER: &str = "guided";

/// What [`train_guided`] made.
#[derive(Debug, Clone)]
pub enum GuidedRun {
    /// A stop ended this run (the losers' model's or the policy's) before the guided
    /// checkpoint was written.
    Stopped(TrainSummary),
    /// The policy's run on the winners and the guided checkpoint made from it.
    Done {
        policy: TrainSummary,
        guided: PathBuf,
    },
}

/// A guided policy in one go, as the Retrain tab trains it: a model of the losers (first, so
/// that missing losers are said before hours of training), then `request`'s DDPM policy of the
/// winners from the same start with the same settings, then the policy guided away from the
/// losers' model at `weight` in `OUT/guided`, listed in the catalog. Both start from
/// `request.init`: its weights are where winners and losers agree, and its normalisers the
/// two models' common units.
pub fn train_guided(
    request: &TrainRequest,
    weight: f64,
    stop: Option<Arc<AtomicBool>>,
    observer: &mut dyn TrainObserver,
) -> Result<GuidedRun> {
    if request.method != Method::Ddpm || request.fit != Outcome::Win {
        bail!(
            "guidance steers a DDPM policy of the winners, not a {} run",
            request.method
        );
    }
    if request.init.is_none() {
        bail!(
            "a guided policy fine-tunes a checkpoint (the reference, or the deployed policy): \
             both models start from its weights and normalisers"
        );
    }
    let losers = TrainRequest {
        fit: Outcome::Lose,
        out: request.out.join(LOSERS_FOLDER),
        ..request.clone()
    };
    observer.phase("1 of 2: a model of the losers");
    let losers = train_dataset(&losers, stop.clone(), observer)?;
    if losers.stopped {
        return Ok(GuidedRun::Stopped(losers));
    }
    observer.phase("2 of 2: the policy, from the same start");
    let policy = train_dataset(request, stop, observer)?;
    if policy.stopped {
        return Ok(GuidedRun::Stopped(policy));
    }
    let guided = request.out.join(GUIDED_FOLDER);
    guide(&GuideRequest {
        policy: policy.best.clone(),
        losers: losers.best,
        weight,
        out: guided.clone(),
    })?;
    Ok(GuidedRun::Done { policy, guided })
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
    if info.training.fitted != Outcome::Win || losers_info.training.fitted != Outcome::Lose {
        bail!(
            "{} must be a policy of the winners and {} a model of the losers (`crease train \
             --fit-losers`)",
            request.policy.display(),
            request.losers.display()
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
    use policy::train::{BEST, LAST};

    #[test]
    fn a_guided_checkpoint_samples_with_both_models_and_is_listed_beside_its_policy() {
        let dir = tempfile::tempdir().unwrap();
        let (mut winners, _) = a_winner_and_a_loser(dir.path());
        let error = train_guided(&winners, 1.5, None, &mut Quiet).unwrap_err();
        assert!(
            error.to_string().contains("fine-tunes a checkpoint"),
            "{error}"
        );
        let start = train_dataset(&winners, None, &mut Quiet).unwrap().last;
        (winners.init, winners.out) = (Some(start), dir.path().join("guided-run"));
        let GuidedRun::Done { policy, guided } =
            train_guided(&winners, 1.5, None, &mut Quiet).unwrap()
        else {
            panic!("nothing stopped it");
        };
        assert_eq!(guided, winners.out.join(GUIDED_FOLDER));
        let request = GuideRequest {
            policy: policy.best,
            losers: winners.out.join(LOSERS_FOLDER).join(BEST),
            weight: 1.5,
            out: guided,
        };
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
        let rows = catalog.catalog().checkpoints().unwrap();
        let row = (rows.iter())
            .find(|r| r.checkpoint.path == listed)
            .expect("listed in the catalog");
        assert_eq!(row.checkpoint.network_evaluations, Some(20));
        assert_eq!(row.checkpoint.loser_guidance, Some(1.5));
        assert_eq!(row.training_items, 1);
        // The start and the policy's best and last beside it; the losers' model is not a
        // policy to deploy.
        assert_eq!(rows.len(), 5, "{rows:?}");

        // The two the wrong way round are refused.
        let swapped = GuideRequest {
            policy: request.losers.clone(),
            losers: request.policy.clone(),
            out: dir.path().join("swapped"),
            ..request.clone()
        };
        let error = guide(&swapped).unwrap_err().to_string();
        assert!(
            error.contains("losers/best must be a policy of the winners"),
            "{error}"
        );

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
