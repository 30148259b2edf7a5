//! Camera sources behind one trait, and the capture stage that runs one: it stamps each
//! frame, hands the newest to inference through a triple buffer (a slow consumer skips
//! stale frames, nothing queues), and detects, reports and recovers a stalled or lost
//! camera by reopening it with exponential backoff.
//!
//! Sources: [`synthetic::SyntheticCamera`] (the training generator), [`replay::ReplayCamera`]
//! (a folder of PNGs), [`zenoh_source::ZenohCamera`] (`ANFR` frames from a simulator or a
//! remote camera) and, with the `v4l2` feature, [`v4l2::V4l2Camera`].

pub mod replay;
pub mod synthetic;
#[cfg(feature = "v4l2")]
pub mod v4l2;
pub mod zenoh_source;

use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use ndarray::Array2;

use super::config::CameraConfig;

/// A frame source failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CameraError {
    /// The source could not be opened (missing device, empty folder, ...).
    #[error("cannot open camera {source_name}: {reason}")]
    Open {
        /// The source, e.g. `v4l2:/dev/video0`.
        source_name: String,
        /// Why.
        reason: String,
    },
    /// The source was working and is now gone (unplugged, replay ended, I/O error).
    #[error("camera {source_name} lost: {reason}")]
    Lost {
        /// The source.
        source_name: String,
        /// Why.
        reason: String,
    },
    /// One frame was unusable; the next may be fine.
    #[error("camera {source_name} gave a malformed frame: {reason}")]
    Malformed {
        /// The source.
        source_name: String,
        /// Why.
        reason: String,
    },
}

/// What one call to [`FrameSource::capture`] produced.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Capture {
    /// A frame was written; with the sender's capture time when the source knows it.
    Frame {
        /// ns since the Unix epoch, if the source stamps frames itself.
        capture_unix_ns: Option<u64>,
    },
    /// No frame within the timeout.
    Nothing,
}

/// One kind of camera. Implementations write frames of the working size (the bank's) as
/// linear sensor values in [0, 1].
pub trait FrameSource: Send {
    /// The source as the config names it, for reports.
    fn name(&self) -> String;
    /// Opens (or reopens) the device.
    fn open(&mut self) -> Result<(), CameraError>;
    /// Releases the device (before a reopen).
    fn close(&mut self);
    /// Waits at most `timeout` for the next frame and writes it into `image`.
    fn capture(
        &mut self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Capture, CameraError>;
}

/// When and in what order a frame was captured; it travels with everything derived from it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp {
    /// 1 for the first frame of this run, 0 for "none yet".
    pub sequence: u64,
    /// Monotonic capture time, for latencies.
    pub captured_at: Instant,
    /// Wall-clock capture time, ns since the Unix epoch (the camera's own when it stamps its
    /// frames): for telemetry, and the planner's step between the camera's own stamps.
    pub capture_unix_ns: u64,
    /// Whether `capture_unix_ns` is the camera's own stamp rather than the wall clock read
    /// here at capture.
    pub camera_stamped: bool,
}

impl Stamp {
    /// The stamp of "no frame yet".
    pub fn none() -> Self {
        Self {
            sequence: 0,
            captured_at: Instant::now(),
            capture_unix_ns: 0,
            camera_stamped: false,
        }
    }

    /// Seconds between the capture of `earlier` and of this frame: by the camera's own
    /// stamps when both have them (frames as they were taken, however late they came), else
    /// by the monotonic clock, which a wall-clock correction cannot step.
    pub fn interval_since(&self, earlier: &Stamp) -> f32 {
        // In f64, then rounded once: the step the simulator's in-process pilot takes for the
        // same two frames, to the last bit.
        let seconds = if self.camera_stamped && earlier.camera_stamped {
            self.capture_unix_ns.saturating_sub(earlier.capture_unix_ns) as f64 * 1e-9
        } else {
            self.captured_at
                .saturating_duration_since(earlier.captured_at)
                .as_secs_f64()
        };
        seconds as f32
    }
}

/// A stamped frame, preallocated once at the working size.
#[derive(Debug, Clone)]
pub struct Frame {
    /// Its stamp.
    pub stamp: Stamp,
    /// Linear sensor values, rows × columns.
    pub image: Array2<f32>,
}

/// Wall-clock time now, ns since the Unix epoch.
pub fn unix_now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos().min(u128::from(u64::MAX)) as u64)
}

/// The camera's condition, as the control loop and telemetry see it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum CameraState {
    /// Not opened yet.
    Starting = 0,
    /// Frames are arriving.
    Ok = 1,
    /// Open, but no frame for longer than the stall timeout.
    Stalled = 2,
    /// Closed after a failure or a long stall; reopening with backoff.
    Reconnecting = 3,
}

impl CameraState {
    /// The telemetry name: `starting`, `ok`, `stalled` or `reconnecting`.
    pub fn name(self) -> &'static str {
        match self {
            Self::Starting => "starting",
            Self::Ok => "ok",
            Self::Stalled => "stalled",
            Self::Reconnecting => "reconnecting",
        }
    }
}

/// Counters the capture stage shares with the rest of the runtime, lock-free.
#[derive(Debug, Default)]
pub struct CameraHealth {
    state: AtomicU8,
    /// Frames handed to inference.
    pub frames: AtomicU64,
    /// Frames skipped as malformed.
    pub malformed: AtomicU64,
    /// Successful reopens after a failure or stall.
    pub reopens: AtomicU64,
}

impl CameraHealth {
    /// The current state.
    pub fn state(&self) -> CameraState {
        match self.state.load(Ordering::Acquire) {
            1 => CameraState::Ok,
            2 => CameraState::Stalled,
            3 => CameraState::Reconnecting,
            _ => CameraState::Starting,
        }
    }

    fn set(&self, state: CameraState) -> CameraState {
        match self.state.swap(state as u8, Ordering::AcqRel) {
            1 => CameraState::Ok,
            2 => CameraState::Stalled,
            3 => CameraState::Reconnecting,
            _ => CameraState::Starting,
        }
    }
}

/// Runs `source` until `running` turns false: capture, publish the newest frame, and
/// recover from stalls and failures by reopening. `source` comes already open (the caller
/// opens it once at start so that a wrong device is a start-up error, not a retry loop).
/// Every transition is logged once.
pub fn run_capture(
    mut source: Box<dyn FrameSource>,
    config: &CameraConfig,
    health: &CameraHealth,
    frames: &mut triple_buffer::Input<Frame>,
    running: &AtomicBool,
    on_frame: &dyn Fn(),
) {
    let name = source.name();
    let stall = Duration::from_secs_f64(config.stall_timeout_s);
    let reopen_after = Duration::from_secs_f64(config.reopen_after_s);
    let backoff_initial = Duration::from_secs_f64(config.reopen_backoff_initial_s);
    let backoff_max = Duration::from_secs_f64(config.reopen_backoff_max_s);
    let poll = stall.min(Duration::from_millis(50));
    let mut backoff = backoff_initial;
    let mut open = true;
    let mut sequence = 0_u64;
    let mut last_frame = Instant::now();
    while running.load(Ordering::Acquire) {
        if !open {
            match source.open() {
                Ok(()) => {
                    open = true;
                    last_frame = Instant::now();
                    if health.state() == CameraState::Reconnecting {
                        health.reopens.fetch_add(1, Ordering::Relaxed);
                    }
                    tracing::info!(camera = %name, "camera open");
                }
                Err(e) => {
                    if health.set(CameraState::Reconnecting) != CameraState::Reconnecting {
                        tracing::error!("{e}; retrying with backoff");
                    } else {
                        tracing::debug!("{e}");
                    }
                    sleep_while_running(backoff, running);
                    backoff = (backoff * 2).min(backoff_max);
                    continue;
                }
            }
        }
        let slot = frames.input_buffer_mut();
        match source.capture(&mut slot.image, poll) {
            Ok(Capture::Frame { capture_unix_ns }) => {
                sequence += 1;
                let now = Instant::now();
                slot.stamp = Stamp {
                    sequence,
                    captured_at: now,
                    capture_unix_ns: capture_unix_ns.unwrap_or_else(unix_now_ns),
                    camera_stamped: capture_unix_ns.is_some(),
                };
                frames.publish();
                health.frames.fetch_add(1, Ordering::Relaxed);
                last_frame = now;
                backoff = backoff_initial;
                if health.set(CameraState::Ok) != CameraState::Ok {
                    tracing::info!(camera = %name, "camera delivering frames");
                }
                on_frame();
            }
            Ok(Capture::Nothing) => {
                let silent = last_frame.elapsed();
                if silent >= reopen_after {
                    tracing::error!(camera = %name, silent_s = silent.as_secs_f64(), "camera stalled too long; reopening");
                    source.close();
                    open = false;
                    health.set(CameraState::Reconnecting);
                } else if silent >= stall && health.set(CameraState::Stalled) == CameraState::Ok {
                    tracing::warn!(camera = %name, silent_s = silent.as_secs_f64(), "camera stalled");
                }
            }
            Err(e @ CameraError::Malformed { .. }) => {
                let skipped = health.malformed.fetch_add(1, Ordering::Relaxed);
                // A sender of garbage must not flood the log too: the first ten, then every
                // power of two.
                if skipped < 10 || skipped.is_power_of_two() {
                    tracing::warn!("{e}; skipped");
                }
            }
            Err(e) => {
                tracing::error!("{e}; reopening");
                source.close();
                open = false;
                health.set(CameraState::Reconnecting);
                sleep_while_running(backoff, running);
                backoff = (backoff * 2).min(backoff_max);
            }
        }
    }
    source.close();
}

/// Sleeps `total`, waking early when `running` turns false.
fn sleep_while_running(total: Duration, running: &AtomicBool) {
    let end = Instant::now() + total;
    while running.load(Ordering::Acquire) {
        let left = end.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return;
        }
        std::thread::sleep(left.min(Duration::from_millis(20)));
    }
}

/// Paces a source at a fixed rate: [`Pacer::wait`] sleeps until the next frame is due,
/// at most `timeout`, and says whether it is due.
#[derive(Debug)]
pub(crate) struct Pacer {
    period: Duration,
    next: Instant,
}

impl Pacer {
    pub(crate) fn new(rate_hz: f64) -> Self {
        Self {
            period: Duration::from_secs_f64(1.0 / rate_hz),
            next: Instant::now(),
        }
    }

    pub(crate) fn restart(&mut self) {
        self.next = Instant::now();
    }

    pub(crate) fn wait(&mut self, timeout: Duration) -> bool {
        let now = Instant::now();
        let left = self.next.saturating_duration_since(now);
        if left > timeout {
            std::thread::sleep(timeout);
            return false;
        }
        std::thread::sleep(left);
        // A late frame starts a new schedule instead of bursting to catch up.
        self.next = (self.next + self.period).max(Instant::now());
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::{Arc, Mutex};

    /// A scripted source: each capture pops the next step.
    struct Scripted {
        steps: Arc<Mutex<Vec<Result<Capture, CameraError>>>>,
        opens: Arc<AtomicU64>,
    }

    impl FrameSource for Scripted {
        fn name(&self) -> String {
            "scripted".to_owned()
        }
        fn open(&mut self) -> Result<(), CameraError> {
            self.opens.fetch_add(1, Ordering::SeqCst);
            Ok(())
        }
        fn close(&mut self) {}
        fn capture(
            &mut self,
            image: &mut Array2<f32>,
            timeout: Duration,
        ) -> Result<Capture, CameraError> {
            let step = self.steps.lock().unwrap().pop();
            match step {
                Some(Ok(Capture::Frame { capture_unix_ns })) => {
                    image.fill(0.5);
                    Ok(Capture::Frame { capture_unix_ns })
                }
                Some(other) => other,
                None => {
                    std::thread::sleep(timeout);
                    Ok(Capture::Nothing)
                }
            }
        }
    }

    #[test]
    fn frames_flow_then_a_stall_is_reported_and_a_loss_reopens() {
        let lost = CameraError::Lost {
            source_name: "scripted".into(),
            reason: "unplugged".into(),
        };
        let malformed = CameraError::Malformed {
            source_name: "scripted".into(),
            reason: "short".into(),
        };
        // Popped from the back: frame, malformed, lost (reopen), frame, then silence.
        let steps = vec![
            Ok(Capture::Frame {
                capture_unix_ns: Some(99),
            }),
            Err(lost),
            Err(malformed),
            Ok(Capture::Frame {
                capture_unix_ns: Some(42),
            }),
        ];
        let steps = Arc::new(Mutex::new(steps));
        let opens = Arc::new(AtomicU64::new(0));
        let mut source = Box::new(Scripted {
            steps: steps.clone(),
            opens: opens.clone(),
        });
        source.open().unwrap();
        let config = CameraConfig {
            stall_timeout_s: 0.05,
            reopen_after_s: 10.0,
            reopen_backoff_initial_s: 0.01,
            ..CameraConfig::default()
        };
        let health = Arc::new(CameraHealth::default());
        let running = Arc::new(AtomicBool::new(true));
        let initial = Frame {
            stamp: Stamp::none(),
            image: Array2::zeros((2, 3)),
        };
        let (mut input, mut output) = triple_buffer::triple_buffer(&initial);
        let thread = {
            let (health, running) = (health.clone(), running.clone());
            std::thread::spawn(move || {
                run_capture(source, &config, &health, &mut input, &running, &|| {});
            })
        };
        let deadline = Instant::now() + Duration::from_secs(5);
        while health.state() != CameraState::Stalled && Instant::now() < deadline {
            std::thread::sleep(Duration::from_millis(5));
        }
        running.store(false, Ordering::Release);
        thread.join().unwrap();
        assert_eq!(health.state(), CameraState::Stalled);
        assert_eq!(health.frames.load(Ordering::SeqCst), 2);
        assert_eq!(health.malformed.load(Ordering::SeqCst), 1);
        assert_eq!(
            opens.load(Ordering::SeqCst),
            2,
            "the loss reopens the camera once"
        );
        assert_eq!(health.reopens.load(Ordering::SeqCst), 1);
        let newest = output.read();
        assert_eq!(
            (newest.stamp.sequence, newest.stamp.capture_unix_ns),
            (2, 99)
        );
        assert!(newest.image.iter().all(|&v| v == 0.5));
        assert!(newest.stamp.camera_stamped);
    }

    #[test]
    fn the_interval_follows_the_camera_stamps_only_when_both_frames_have_them() {
        let at = Instant::now();
        let stamp = |offset_ms: u64, unix_ns: u64, camera_stamped: bool| Stamp {
            sequence: 1,
            captured_at: at + Duration::from_millis(offset_ms),
            capture_unix_ns: unix_ns,
            camera_stamped,
        };
        // Arrived 80 ms apart, taken 50 ms apart: the camera's stamps win.
        let taken = stamp(80, 1_050_000_000, true).interval_since(&stamp(0, 1_000_000_000, true));
        assert!((taken - 0.05).abs() < 1e-6, "{taken}");
        // Stamped here, the wall clock stepped back 10 s between the frames (an NTP
        // correction): the monotonic 50 ms stands.
        let local =
            stamp(50, 1_000_000_000, false).interval_since(&stamp(0, 11_000_000_000, false));
        assert!((local - 0.05).abs() < 1e-6, "{local}");
        // One of each: the monotonic clock, never a difference of two different clocks.
        let mixed = stamp(50, 5, true).interval_since(&stamp(0, 1_000_000_000, false));
        assert!((mixed - 0.05).abs() < 1e-6, "{mixed}");
    }
}
