//! Terminal progress of a training run (`indicatif`): step, loss, steps/s, Gaussian count and
//! process memory. Drawn on stderr, and only when stderr is a terminal; otherwise (a service's
//! log, a pipe) the same figures go to the log (`tracing`, info) at every tenth of the run.

use std::time::Instant;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use super::memory::{human_bytes, rss_bytes};
use super::StepInfo;

/// Progress bar over the steps of one run.
#[derive(Debug)]
pub struct TrainProgress {
    bar: ProgressBar,
    steps: u64,
    start: Instant,
    first_step: u64,
    rss: Option<u64>,
}

/// Steps between reads of `/proc/self/status`.
const MEMORY_EVERY: u64 = 10;

impl TrainProgress {
    /// A bar for `steps` steps on stderr (hidden when stderr is not a terminal).
    pub fn new(steps: u64) -> Self {
        let bar = ProgressBar::with_draw_target(Some(steps), ProgressDrawTarget::stderr());
        let style = ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg}")
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> ");
        bar.set_style(style);
        Self { bar, steps, start: Instant::now(), first_step: 0, rss: rss_bytes() }
    }

    /// Whether the bar is drawn at all.
    pub fn is_hidden(&self) -> bool {
        self.bar.is_hidden()
    }

    /// Shows one finished step.
    pub fn update(&mut self, info: &StepInfo) {
        if self.first_step == 0 {
            self.first_step = info.step;
            self.start = Instant::now();
        }
        if info.step.is_multiple_of(MEMORY_EVERY) {
            self.rss = rss_bytes();
        }
        let dt = self.start.elapsed().as_secs_f64();
        let rate = if dt > 0.0 { (info.step - self.first_step) as f64 / dt } else { 0.0 };
        let msg = format!(
            "loss {} | {:.2} steps/s | {} Gaussians | {}",
            wheat3dgs_core::text::significant(f64::from(info.loss), 4),
            rate,
            info.gaussians,
            self.rss.map_or_else(|| "memory ?".to_string(), human_bytes)
        );
        if self.bar.is_hidden() {
            if info.step.is_multiple_of((self.steps / 10).max(1)) || info.step == self.steps {
                tracing::info!("step {}/{}: {msg}", info.step, self.steps);
            }
        } else {
            self.bar.set_position(info.step);
            self.bar.set_message(msg);
        }
    }

    /// Removes the bar.
    pub fn finish(&self) {
        self.bar.finish_and_clear();
    }
}
