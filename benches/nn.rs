//! `cargo bench --bench nn`: the neural-network speed benchmark of docs/RESULTS.md (issue 5),
//! our kernels and PyTorch side by side with the same threads, as `bash benches/nn.sh` runs
//! it. Settings come from the environment, as for the script: `THREADS` (default "2 1"),
//! `REPEATS` (7), `ROUNDS` (3), `FRAMES` (10000), `CANDLE` (1), `OMP_WAIT_POLICY` (passive).
//!
//! The work is in the script because each thread count needs a fresh process (rayon reads
//! `RAYON_NUM_THREADS` once) and PyTorch runs in its own pinned venv.

use std::process::{Command, ExitCode};

fn main() -> ExitCode {
    // cargo passes `--bench` and any filter; the script takes none.
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/nn.sh");
    match Command::new("bash").arg(script).status() {
        Ok(s) if s.success() => ExitCode::SUCCESS,
        Ok(s) => {
            eprintln!("error: {script} failed ({s}); its output above says why");
            ExitCode::FAILURE
        }
        Err(e) => {
            eprintln!("error: cannot run `bash {script}`: {e} (is bash installed?)");
            ExitCode::FAILURE
        }
    }
}
