//! Latency bookkeeping for the loop: fixed-size windows of recent samples with their
//! median and 99th percentile, and the JSON summary published on `<prefix>/stats`.
//! Everything is allocated once; recording a sample never allocates.

use serde::Serialize;

/// The most recent `capacity` samples of one latency, ms.
#[derive(Debug, Clone)]
pub struct LatencyWindow {
    samples: Vec<f32>,
    next: usize,
    filled: bool,
    scratch: Vec<f32>,
    total: u64,
}

/// Median and 99th percentile of a window, ms (0 when empty).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Percentiles {
    /// Median.
    pub p50: f32,
    /// 99th percentile.
    pub p99: f32,
}

impl LatencyWindow {
    /// A window of the last `capacity` samples.
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            samples: vec![0.0; capacity],
            next: 0,
            filled: false,
            scratch: Vec::with_capacity(capacity),
            total: 0,
        }
    }

    /// Adds one sample, ms.
    pub fn record(&mut self, value_ms: f32) {
        self.samples[self.next] = value_ms;
        self.next += 1;
        if self.next == self.samples.len() {
            self.next = 0;
            self.filled = true;
        }
        self.total += 1;
    }

    /// Samples recorded since the start (not only those still in the window).
    pub fn total(&self) -> u64 {
        self.total
    }

    /// Nearest-rank p50 and p99 of the samples in the window.
    pub fn percentiles(&mut self) -> Percentiles {
        let held = if self.filled {
            self.samples.len()
        } else {
            self.next
        };
        if held == 0 {
            return Percentiles::default();
        }
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.samples[..held]);
        let mut rank = |q: f64| {
            // Nearest rank: the smallest value with at least q of the samples at or below it.
            let index = ((q * held as f64).ceil() as usize).clamp(1, held) - 1;
            let (_, value, _) = self.scratch.select_nth_unstable_by(index, f32::total_cmp);
            *value
        };
        Percentiles {
            p50: rank(0.50),
            p99: rank(0.99),
        }
    }
}

/// Per-stage latencies of the loop, ms.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StageLatencies {
    /// Capture to the backend starting on the frame: the handoff, plus the rest of the
    /// previous frame's inference when a frame lands while the backend is busy.
    pub frame_wait: Percentiles,
    /// The backend (AsterNet or DoG) on one frame.
    pub inference: Percentiles,
    /// The planner on one depth map.
    pub planner: Percentiles,
    /// Capture to the setpoint leaving on MAVLink.
    pub frame_to_setpoint: Percentiles,
    /// Frame to setpoint minus the frame's wait and inference: the planner, the handoff to
    /// the control stage and the MAVLink send.
    pub loop_overhead: Percentiles,
}

/// Rates over the last stats period, Hz.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct Rates {
    /// Frames from the camera.
    pub capture: f32,
    /// Frames through the backend.
    pub inference: f32,
    /// Setpoint decisions.
    pub control: f32,
}

/// The `<prefix>/stats` message.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize)]
pub struct StatsReport {
    /// Since start, s.
    pub uptime_s: f32,
    /// Frames the camera delivered.
    pub frames_captured: u64,
    /// Frames the backend processed.
    pub frames_inferred: u64,
    /// Frames overwritten before inference took them (stale frames skipped).
    pub frames_dropped: u64,
    /// Setpoint decisions (each sends one setpoint when the autopilot accepts them): one per
    /// fresh plan, and one per tick while perception is late.
    pub control_ticks: u64,
    /// Gaps between setpoint decisions longer than 1.5 tick periods.
    pub missed_ticks: u64,
    /// Times setpoints began to go out (the autopilot heard, armed and in GUIDED after it
    /// was not), each of which starts the planner afresh.
    pub engagements: u64,
    /// Rates over the last period.
    pub rates_hz: Rates,
    /// Latencies over the last window.
    pub latency_ms: StageLatencies,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank_over_the_window() {
        let mut window = LatencyWindow::new(100);
        assert_eq!(window.percentiles(), Percentiles::default());
        for value in (1..=100).rev() {
            window.record(value as f32);
        }
        assert_eq!(
            window.percentiles(),
            Percentiles {
                p50: 50.0,
                p99: 99.0
            }
        );
        // 50 samples of 1000 overwrite the 50 oldest (100 down to 51): 1..=50 and 50 x 1000 remain.
        for _ in 0..50 {
            window.record(1000.0);
        }
        assert_eq!(
            window.percentiles(),
            Percentiles {
                p50: 50.0,
                p99: 1000.0
            }
        );
        assert_eq!(window.total(), 150);
        let mut three = LatencyWindow::new(8);
        for v in [3.0, 1.0, 2.0] {
            three.record(v);
        }
        assert_eq!(three.percentiles(), Percentiles { p50: 2.0, p99: 3.0 });
    }
}
