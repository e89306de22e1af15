//! Progress of long commands on stderr (issue 25), one way for every command.
//!
//! A [`Progress`] counts units of work (episodes, gradient steps, updates, …) towards a total
//! and shows them in one of three [`Mode`]s, chosen once when it is made:
//!
//! - [`Mode::Bar`] (stderr is a terminal): an [`indicatif`] bar redrawn in place — label, bar,
//!   done/total and unit, indicatif's rate and ETA, and a message (the stage, map, CAVs, last
//!   success rate, …).
//! - [`Mode::Log`] (stderr is a file or a pipe): a plain line now and then — when another 10 % of
//!   the total is done or 30 s have passed since the last line, whichever comes first, never
//!   within 2 s of the previous line (or of the start), none at the total — and a last line from
//!   [`Progress::finish`] with the time taken. No `\r`, no escape sequences, no bar.
//! - [`Mode::Quiet`]: nothing at all (`--json`, or progress not wanted).
//!
//! Progress never goes to stdout, which carries the commands' JSON summaries. [`Progress::inc`]
//! and [`Progress::set_position`] take `&self`, so the threads of
//! [`crate::episode::run_many`] share one.
//!
//! ```
//! use hil_sim::progress::{Mode, Progress};
//!
//! // `Mode::auto(!json)` in a command; quiet here, so the doc test prints nothing.
//! let p = Progress::new(Mode::Quiet, "eval", 100, "episodes");
//! p.set_message("cross4 · 1 CAV");
//! std::thread::scope(|s| {
//!     for _ in 0..2 {
//!         s.spawn(|| (0..50).for_each(|_| p.inc(1)));
//!     }
//! });
//! p.finish();
//! assert_eq!(p.position(), 100);
//! ```

use std::borrow::Cow;
use std::io::IsTerminal;
use std::sync::Mutex;
use std::time::Duration;

use indicatif::{
    FormattedDuration, HumanDuration, HumanFloatCount, ProgressBar, ProgressDrawTarget,
    ProgressStyle,
};

/// How a [`Progress`] shows itself.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// A bar redrawn in place on stderr (a terminal).
    Bar,
    /// An occasional plain line on stderr (a log file or a pipe).
    Log,
    /// Nothing.
    Quiet,
}

impl Mode {
    /// The mode for a command that wants progress (`wanted`: not `--json`, progress not switched
    /// off) when stderr `terminal` is a terminal or not.
    pub fn pick(wanted: bool, terminal: bool) -> Mode {
        match (wanted, terminal) {
            (false, _) => Mode::Quiet,
            (true, true) => Mode::Bar,
            (true, false) => Mode::Log,
        }
    }

    /// [`Mode::pick`] on this process's stderr. A terminal that indicatif would not draw on
    /// (`TERM=dumb`) counts as none, so it gets the plain lines instead of nothing.
    pub fn auto(wanted: bool) -> Mode {
        let drawable = std::io::stderr().is_terminal() && !ProgressDrawTarget::stderr().is_hidden();
        Mode::pick(wanted, drawable)
    }
}

/// In [`Mode::Log`]: a line when another tenth of the total is done …
const LOG_TENTHS: u64 = 10;
/// … or when this long has passed since the last line, whichever comes first …
const LOG_INTERVAL: Duration = Duration::from_secs(30);
/// … but never within this long of the last line (or of the start).
const LOG_MIN_GAP: Duration = Duration::from_secs(2);

/// When [`Mode::Log`] prints: the rule of the module docs, on positions and elapsed times given
/// to it (so it is tested without a clock).
#[derive(Debug)]
struct Throttle {
    /// The total: reaching it is left to the final line.
    total: u64,
    /// Positions between two marks (a tenth of the total, at least 1).
    step: u64,
    interval: Duration,
    min_gap: Duration,
    /// When the last line was printed (the start before the first).
    last: Duration,
    /// The position that makes the next line due.
    next_mark: u64,
}

impl Throttle {
    fn new(total: u64, interval: Duration, min_gap: Duration) -> Throttle {
        let step = total.div_ceil(LOG_TENTHS).max(1);
        Throttle {
            total,
            step,
            interval,
            min_gap,
            last: Duration::ZERO,
            next_mark: step,
        }
    }

    /// Whether a line is due at position `pos`, `elapsed` after the start; if so, it counts as
    /// printed. Never at the total or past it: [`Progress::finish`]'s line says that.
    fn due(&mut self, pos: u64, elapsed: Duration) -> bool {
        let since = elapsed.saturating_sub(self.last);
        if pos >= self.total
            || since < self.min_gap
            || (pos < self.next_mark && since < self.interval)
        {
            return false;
        }
        self.last = elapsed;
        self.next_mark = (pos / self.step + 1) * self.step;
        true
    }
}

/// Progress of one batch of work towards a total (module docs).
pub struct Progress {
    mode: Mode,
    bar: ProgressBar,
    label: String,
    unit: &'static str,
    /// [`Mode::Log`] only.
    throttle: Option<Mutex<Throttle>>,
}

impl Progress {
    /// Progress of `total` `unit`s (plural: "episodes", "steps", "updates") labelled `label`
    /// ("eval", "offline left", "online", …), shown as `mode` says.
    pub fn new(mode: Mode, label: &str, total: u64, unit: &'static str) -> Progress {
        let bar = match mode {
            Mode::Bar => {
                let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
                // The unit goes into the template as text: braces would be read as keys.
                let unit_text = unit.replace('{', "{{").replace('}', "}}");
                let template = format!(
                    "{{prefix}} [{{bar:20}}] {{pos}}/{{len}} {unit_text} · {{per_sec:1}} · \
                     ETA {{eta}} · {{wide_msg}}"
                );
                bar.set_style(
                    ProgressStyle::with_template(&template)
                        .unwrap_or_else(|_| ProgressStyle::default_bar()),
                );
                bar.set_prefix(label.to_string());
                bar
            }
            // Hidden, but still counting: its rate and ETA are what the log lines print.
            Mode::Log | Mode::Quiet => {
                ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::hidden())
            }
        };
        Progress {
            mode,
            bar,
            label: label.to_string(),
            unit,
            throttle: (mode == Mode::Log)
                .then(|| Mutex::new(Throttle::new(total, LOG_INTERVAL, LOG_MIN_GAP))),
        }
    }

    /// Progress that shows nothing (for a batch inside another one, e.g. the online stage's
    /// model selection).
    pub fn quiet() -> Progress {
        Progress::new(Mode::Quiet, "", 0, "")
    }

    /// The mode it was made with.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// `n` more units are done (from any thread).
    pub fn inc(&self, n: u64) {
        self.bar.inc(n);
        self.maybe_log();
    }

    /// `pos` units are done in all.
    pub fn set_position(&self, pos: u64) {
        self.bar.set_position(pos);
        self.maybe_log();
    }

    /// Units done so far.
    pub fn position(&self) -> u64 {
        self.bar.position()
    }

    /// What the bar and the log lines say after the numbers: the stage, map, CAVs, last success
    /// rate, …
    pub fn set_message(&self, msg: impl Into<Cow<'static, str>>) {
        if self.mode != Mode::Quiet {
            self.bar.set_message(msg);
        }
    }

    /// The batch is over: the bar stays at its last state; in [`Mode::Log`], a last line with
    /// the time taken.
    pub fn finish(&self) {
        self.bar.finish();
        if self.mode == Mode::Log {
            eprintln!("{}", self.line(true, self.bar.position()));
        }
    }

    /// A [`Mode::Log`] line when one is due.
    fn maybe_log(&self) {
        let Some(throttle) = &self.throttle else {
            return;
        };
        // Another thread deciding right now: this one's news will be in the next line.
        let Ok(mut t) = throttle.try_lock() else {
            return;
        };
        let pos = self.bar.position();
        if t.due(pos, self.bar.elapsed()) {
            drop(t);
            eprintln!("{}", self.line(false, pos));
        }
    }

    /// `LABEL: DONE/TOTAL UNIT · RATE UNIT/s · ETA T · MESSAGE`, or at the end
    /// `LABEL: DONE/TOTAL UNIT in T · RATE UNIT/s · MESSAGE` (T in seconds below a minute, else
    /// `HH:MM:SS`), DONE being `pos` (the position the throttle decided on: another thread may
    /// have moved the bar since). Rate and ETA are indicatif's.
    fn line(&self, last: bool, pos: u64) -> String {
        let total = self.bar.length().unwrap_or(0);
        let rate = HumanFloatCount(self.bar.per_sec());
        let time = if last {
            let took = self.bar.elapsed();
            let took = if took < Duration::from_secs(60) {
                format!("{:.1} s", took.as_secs_f64())
            } else {
                FormattedDuration(took).to_string()
            };
            format!(" in {took} · {rate:.1} {}/s", self.unit)
        } else {
            format!(
                " · {rate:.1} {}/s · ETA {:#}",
                self.unit,
                HumanDuration(self.bar.eta())
            )
        };
        let msg = self.bar.message();
        format!(
            "{}: {}/{total} {}{time}{}{msg}",
            self.label,
            pos,
            self.unit,
            if msg.is_empty() { "" } else { " · " },
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(secs: u64) -> Duration {
        Duration::from_secs(secs)
    }

    #[test]
    fn the_mode_follows_the_wish_then_the_terminal() {
        assert_eq!(Mode::pick(true, true), Mode::Bar);
        assert_eq!(Mode::pick(true, false), Mode::Log);
        assert_eq!(Mode::pick(false, true), Mode::Quiet, "--json on a terminal");
        assert_eq!(Mode::pick(false, false), Mode::Quiet);
        assert_eq!(Mode::auto(false), Mode::Quiet);
    }

    #[test]
    fn log_lines_come_every_tenth_but_not_within_the_minimum_gap() {
        let mut t = Throttle::new(100, s(30), s(2));
        // A fast batch: the first tenths pass within 2 s of the start.
        assert!(!t.due(10, Duration::from_millis(500)));
        assert!(!t.due(30, Duration::from_millis(1900)));
        // Past 2 s a passed mark makes a line, and the next mark is the next tenth.
        assert!(t.due(31, s(3)));
        assert!(!t.due(39, s(10)), "below the next mark (40), 7 s after");
        assert!(!t.due(40, s(4)), "at the mark, but 1 s after the last line");
        assert!(t.due(40, s(5)));
        assert!(!t.due(45, s(6)));
        // The positions that print over a whole batch of 100 steps at 10 a second (the 100th
        // is the final line's).
        let mut t = Throttle::new(100, s(30), s(2));
        let printed: Vec<u64> = (1..=100)
            .filter(|&p| t.due(p, Duration::from_millis(100 * p)))
            .collect();
        assert_eq!(printed, [20, 40, 60, 80]);
        assert!(!t.due(100, s(100)), "not at the total, however late");
    }

    #[test]
    fn a_slow_batch_logs_on_the_interval() {
        // 1,000 updates of a minute each: a tenth is 100 minutes, so lines come every 30 s.
        let mut t = Throttle::new(1000, s(30), s(2));
        assert!(!t.due(0, s(29)));
        assert!(t.due(0, s(30)));
        assert!(!t.due(1, s(59)));
        assert!(t.due(1, s(60)));
        // A tenth done before the interval is up still prints.
        assert!(t.due(100, s(65)));
    }

    #[test]
    fn a_small_total_marks_every_unit() {
        // 3 DAgger iterations: each is a mark (the last is the final line's); a total of 0
        // does not divide by zero.
        let mut t = Throttle::new(3, s(30), Duration::ZERO);
        assert!(t.due(1, s(1)));
        assert!(t.due(2, s(1)));
        assert!(!t.due(3, s(1)));
        let mut t = Throttle::new(0, s(30), Duration::ZERO);
        assert!(!t.due(0, s(100)));
        assert!(!t.due(1, s(100)));
    }

    #[test]
    fn a_log_line_is_plain_and_quiet_progress_still_counts() {
        let p = Progress::new(Mode::Log, "eval", 40, "episodes");
        p.set_message("cross4 · 1 CAV");
        for _ in 0..10 {
            p.inc(1);
        }
        let line = p.line(false, p.position());
        assert!(
            line.starts_with("eval: 10/40 episodes · ") && line.contains("episodes/s · ETA "),
            "{line}"
        );
        assert!(line.ends_with(" · cross4 · 1 CAV"), "{line}");
        let last = p.line(true, p.position());
        assert!(last.starts_with("eval: 10/40 episodes in "), "{last}");
        for l in [&line, &last] {
            assert!(!l.contains(['\r', '\n', '\x1b', '█', '░']), "{l:?}");
        }
        let q = Progress::new(Mode::Quiet, "eval", 40, "episodes");
        q.set_position(7);
        q.inc(3);
        assert_eq!((q.position(), q.mode()), (10, Mode::Quiet));
        assert_eq!(Progress::quiet().mode(), Mode::Quiet);
    }
}
