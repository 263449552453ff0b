//! Progress of long work, for a person at a terminal and for a log file alike. On a terminal
//! it is indicatif's bar; when stderr is not a terminal (a log, a batch job) a bar would be
//! hidden, so a line is written instead every [`LOG_INTERVAL`]: stage, done/total, rate and
//! time left. A ticker thread writes it, so a long step still shows that work goes on.

use std::io::IsTerminal;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crossbeam::channel::{bounded, RecvTimeoutError, Sender};

/// How often a progress line is written to a non-terminal stderr.
pub const LOG_INTERVAL: Duration = Duration::from_secs(30);

#[derive(Clone)]
struct State {
    stage: String,
    message: String,
    pos: u64,
    len: u64,
    /// When the stage began, and where it stood then: the rate is of this stage alone.
    since: Instant,
}

/// A stage's progress: `set_stage`, `set_length`, `set_position` / `inc`, `finish`.
pub struct Progress {
    bar: indicatif::ProgressBar,
    state: Arc<Mutex<State>>,
    stop: Option<Sender<()>>,
    ticker: Option<std::thread::JoinHandle<()>>,
}

impl Progress {
    /// A bar when stderr is a terminal, else log lines every [`LOG_INTERVAL`].
    pub fn new(stage: &str, len: u64) -> Progress {
        if std::io::stderr().is_terminal() {
            Progress::with_bar(stage, len)
        } else {
            Progress::logging(stage, len, LOG_INTERVAL)
        }
    }

    /// Neither bar nor lines (a test, or a caller that reports otherwise).
    pub fn hidden() -> Progress {
        Progress::quiet(indicatif::ProgressBar::hidden(), "", 0)
    }

    /// A progress without a ticker: the bar is all it shows.
    fn quiet(bar: indicatif::ProgressBar, stage: &str, len: u64) -> Progress {
        Progress {
            bar,
            state: Arc::new(Mutex::new(State::new(stage, len))),
            stop: None,
            ticker: None,
        }
    }

    fn with_bar(stage: &str, len: u64) -> Progress {
        let bar = indicatif::ProgressBar::new(len);
        bar.set_style(
            indicatif::ProgressStyle::with_template(
                "{prefix:>24} [{bar:30}] {pos}/{len} {elapsed} (eta {eta}) {msg}",
            )
            .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()),
        );
        bar.set_prefix(stage.to_string());
        Progress::quiet(bar, stage, len)
    }

    /// Lines to stderr every `interval` (public for the test of the log format).
    pub fn logging(stage: &str, len: u64, interval: Duration) -> Progress {
        let state = Arc::new(Mutex::new(State::new(stage, len)));
        let (stop, stopped) = bounded::<()>(1);
        let shared = state.clone();
        let ticker = std::thread::Builder::new()
            .name("progress".into())
            .spawn(move || loop {
                match stopped.recv_timeout(interval) {
                    Err(RecvTimeoutError::Timeout) => {
                        if let Ok(s) = shared.lock() {
                            eprintln!("{}", s.line());
                        }
                    }
                    _ => return,
                }
            })
            .ok();
        Progress {
            bar: indicatif::ProgressBar::hidden(),
            state,
            stop: Some(stop),
            ticker,
        }
    }

    fn update(&self, f: impl FnOnce(&mut State)) {
        if let Ok(mut s) = self.state.lock() {
            f(&mut s);
        }
    }

    /// A new stage: its name and length; the position and the rate start again.
    pub fn set_stage(&self, stage: &str, len: u64) {
        self.bar.set_prefix(stage.to_string());
        self.bar.set_length(len);
        self.bar.set_position(0);
        self.bar.reset_elapsed();
        self.bar.reset_eta();
        self.update(|s| *s = State::new(stage, len));
    }

    /// Where a staged job stands (the map builders' `progress(stage, pos, len)` callbacks):
    /// a new stage name starts a new stage.
    pub fn report(&self, stage: &str, pos: u64, len: u64) {
        let same = self.state.lock().map(|s| s.stage == stage).unwrap_or(false);
        if !same {
            self.set_stage(stage, len);
        }
        self.set_length(len);
        self.set_position(pos);
    }

    pub fn set_length(&self, len: u64) {
        self.bar.set_length(len);
        self.update(|s| s.len = len);
    }

    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.update(|s| s.pos = pos);
    }

    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.update(|s| s.pos += n);
    }

    /// A short note after the counts (the loss, say).
    pub fn set_message(&self, message: String) {
        self.update(|s| s.message.clone_from(&message));
        self.bar.set_message(message);
    }

    /// The line a log gets now.
    pub fn line(&self) -> String {
        self.state.lock().map(|s| s.line()).unwrap_or_default()
    }

    /// Clears the bar; a log gets the stage's last line. (Dropping stops the ticker.)
    pub fn finish(self) {
        self.bar.finish_and_clear();
        if self.stop.is_some() {
            eprintln!("{}", self.line());
        }
    }
}

impl Drop for Progress {
    fn drop(&mut self) {
        // Dropping the sender wakes the ticker, which then ends; joining it means no line
        // is written after the stage is over.
        self.stop.take();
        if let Some(t) = self.ticker.take() {
            let _ = t.join();
        }
    }
}

impl State {
    fn new(stage: &str, len: u64) -> State {
        State {
            stage: stage.to_string(),
            message: String::new(),
            pos: 0,
            len,
            since: Instant::now(),
        }
    }

    fn line(&self) -> String {
        let secs = self.since.elapsed().as_secs_f64();
        let rate = if secs > 0.0 {
            self.pos as f64 / secs
        } else {
            0.0
        };
        let left = if rate > 0.0 && self.len >= self.pos {
            format!("{:.0} s left", (self.len - self.pos) as f64 / rate)
        } else {
            "time left unknown".into()
        };
        let mut line = format!(
            "progress: {}: {}/{} ({:.2}/s, {:.0} s so far, {left})",
            self.stage, self.pos, self.len, rate, secs
        );
        if !self.message.is_empty() {
            line.push_str(", ");
            line.push_str(&self.message);
        }
        line
    }
}

/// A command that writes to stdout ends quietly, as other command-line tools do, when the
/// reader closes the pipe (`gsreloc eval live | head`): SIGPIPE's default action instead of
/// Rust's, which ignores it and turns the next `println!` into a panic. Not for the tracking
/// daemon, whose sockets must see EPIPE and drop the client instead of ending.
pub fn end_quietly_on_closed_pipe() {
    // SAFETY: signal(2) with SIG_DFL at start-up, before any thread is spawned; it changes
    // this process's disposition of SIGPIPE and nothing else.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_log_line_gives_stage_counts_rate_and_time_left() {
        let p = Progress::logging("training 1/3", 100, Duration::from_secs(3600));
        p.update(|s| s.since = Instant::now() - Duration::from_secs(10));
        p.set_position(25);
        p.set_message("loss 0.12".into());
        let line = p.line();
        assert!(
            line.starts_with("progress: training 1/3: 25/100 ("),
            "{line}"
        );
        // 25 in 10 s: 2.5 a second, 75 left at that rate is 30 s.
        assert!(
            line.contains("2.50/s") && line.contains("30 s left"),
            "{line}"
        );
        assert!(line.ends_with("loss 0.12"), "{line}");
        p.set_stage("held-out frames", 8);
        assert!(p.line().contains("held-out frames: 0/8"), "{}", p.line());
        p.finish();
    }
}
