//! Progress bars (indicatif), hidden when asked or under CI.

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A progress bar of `len` steps drawn with `template`, hidden when `progress` is false or
/// the `CI` variable is set.
pub fn progress_bar(len: u64, progress: bool, template: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    if !progress || std::env::var_os("CI").is_some() {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(ProgressStyle::with_template(template).expect("valid template"));
    bar
}
