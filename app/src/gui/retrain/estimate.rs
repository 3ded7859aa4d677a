//! How long a training run will take on this machine, shown before it starts: the median time
//! of a few training steps of the chosen model, method, batch and precision, measured on a
//! worker thread on synthetic batches of the model's shapes whenever one of those changes.

use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;

use policy::PolicyConfig;
use policy::Precision;
use policy::loss::Method;

/// Timed steps per measurement, after one warm-up step.
const TIMED_STEPS: usize = 3;

/// The model a run trains: a fresh preset or a checkpoint's.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ModelSource {
    Preset(String),
    Checkpoint(PathBuf),
}

/// Everything a step's time depends on.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StepTimeKey {
    pub model: ModelSource,
    pub method: Method,
    /// Distillation: the student's network evaluations per chunk.
    pub student_steps: Option<usize>,
    pub batch: usize,
    pub precision: Precision,
}

/// What a measurement thread hands back: seconds per step, or why it could not measure.
type Measurement = Arc<Mutex<Option<Result<f64, String>>>>;

/// The latest step-time measurement and what it was measured for.
#[derive(Default)]
pub struct StepTimeProbe {
    latest: Option<Probe>,
}

/// One measurement, running or done.
struct Probe {
    key: StepTimeKey,
    result: Measurement,
    thread: Option<JoinHandle<()>>,
}

impl StepTimeProbe {
    /// Seconds per step for `key`; `None` while it is being measured. Starts a measurement when
    /// the choices changed, once the one in flight (if any) has finished: two at once would
    /// each slow the other down and measure nothing.
    pub fn seconds(&mut self, key: &StepTimeKey) -> Option<Result<f64, String>> {
        if let Some(probe) = &self.latest {
            let result = probe
                .result
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .clone();
            if probe.key == *key || result.is_none() {
                return result.filter(|_| probe.key == *key);
            }
        }
        // The old probe has finished: dropping it joins a thread that has ended.
        self.latest = Some(Probe::start(key.clone()));
        None
    }

    /// Whether a measurement is running.
    pub fn measuring(&self) -> bool {
        let running = |thread: &JoinHandle<()>| !thread.is_finished();
        self.latest
            .as_ref()
            .is_some_and(|probe| probe.thread.as_ref().is_some_and(running))
    }
}

impl Probe {
    fn start(key: StepTimeKey) -> Probe {
        let result = Measurement::default();
        let shared = result.clone();
        let measured_key = key.clone();
        let thread = std::thread::spawn(move || {
            let measured = measure(&measured_key).map_err(|e| format!("{e:#}"));
            *shared.lock().unwrap_or_else(|e| e.into_inner()) = Some(measured);
        });
        Probe {
            key,
            result,
            thread: Some(thread),
        }
    }
}

impl Drop for Probe {
    /// Waits for the measurement (a few steps): libtorch torn down at exit under a thread
    /// still computing crashes the process.
    fn drop(&mut self) {
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

fn measure(key: &StepTimeKey) -> anyhow::Result<f64> {
    let mut config = match &key.model {
        ModelSource::Preset(name) => PolicyConfig::preset(name)?,
        ModelSource::Checkpoint(dir) => policy::checkpoint::read_info(dir)?.policy,
    };
    if let Some(steps) = key.student_steps {
        config.diffusion = config.diffusion.student(steps);
    }
    policy::bench::training_step_seconds(
        &config,
        policy::device::select_device(),
        key.method,
        key.batch,
        key.precision,
        TIMED_STEPS,
    )
}

/// How the estimate was measured, for its hover text.
pub const HOW_MEASURED: &str = "The median of a few training steps measured just now on \
    synthetic batches of this model's shapes, method, batch and precision. Reading and decoding \
    the data comes first and is not included.";

/// The estimate in words: `steps` at the measured time per step.
pub fn describe(steps: usize, seconds_per_step: f64) -> String {
    format!(
        "Takes about {} here ({seconds_per_step:.2} s a step, measured now)",
        super::format_duration(steps as f64 * seconds_per_step)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_step_time_is_measured_once_per_choice_and_again_when_the_choice_changes() {
        let mut probe = StepTimeProbe::default();
        let mut key = StepTimeKey {
            model: ModelSource::Preset("lite-lowdim".into()),
            method: Method::Ddpm,
            student_steps: None,
            batch: 2,
            precision: Precision::F32,
        };
        let wait = |probe: &mut StepTimeProbe, key: &StepTimeKey| loop {
            if let Some(result) = probe.seconds(key) {
                return result.unwrap();
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        let ddpm = wait(&mut probe, &key);
        assert!(ddpm > 0.0 && ddpm.is_finite());
        assert_eq!(
            probe.seconds(&key),
            Some(Ok(ddpm)),
            "kept, not measured again"
        );
        key.method = Method::Rko;
        assert_eq!(probe.seconds(&key), None, "a new choice is measured anew");
        assert!(wait(&mut probe, &key) > 0.0);
        // A student's step also runs its teacher's sampler.
        key.method = Method::Distill;
        key.student_steps = Some(2);
        assert!(wait(&mut probe, &key) > 0.0);
    }

    #[test]
    fn a_checkpoint_that_cannot_be_read_says_so_instead_of_an_estimate() {
        let mut probe = StepTimeProbe::default();
        let key = StepTimeKey {
            model: ModelSource::Checkpoint("/nonexistent/checkpoint".into()),
            method: Method::Ddpm,
            student_steps: None,
            batch: 2,
            precision: Precision::F32,
        };
        let error = loop {
            if let Some(result) = probe.seconds(&key) {
                break result.unwrap_err();
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        };
        assert!(error.contains("/nonexistent/checkpoint"), "{error}");
    }

    #[test]
    fn the_estimate_reads_in_minutes() {
        assert_eq!(
            describe(2000, 0.25),
            "Takes about 8 min 20 s here (0.25 s a step, measured now)"
        );
    }
}
