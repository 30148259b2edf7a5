//! The Zenoh camera: `ANFR` frames (see [`crate::wire`]) from a simulator or a
//! remote camera.
//!
//! Each message is decoded as it arrives, in Zenoh's callback, into a one-frame mailbox that
//! keeps only the newest well-formed frame: a slow loop skips stale frames instead of
//! queueing them, and a malformed message is counted and dropped there, so a peer flooding
//! the key with garbage cannot displace the frames of the real camera.

use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::Duration;

use ndarray::Array2;
use zenoh::Wait;
use zenoh::pubsub::Subscriber;

use super::{CameraError, Capture, FrameSource};
use crate::wire::{FrameHeader, decode_frame_into};

/// The newest well-formed frame not yet captured, and the malformed messages since the last
/// report.
#[derive(Debug)]
struct Slot {
    image: Array2<f32>,
    fresh: Option<FrameHeader>,
    malformed: u64,
    first_error: Option<String>,
}

/// Where Zenoh's callback leaves frames for the capture stage.
#[derive(Debug)]
struct Mailbox {
    slot: Mutex<Slot>,
    arrived: Condvar,
}

impl Mailbox {
    fn new(size: (usize, usize)) -> Self {
        Self {
            slot: Mutex::new(Slot {
                image: Array2::zeros(size),
                fresh: None,
                malformed: 0,
                first_error: None,
            }),
            arrived: Condvar::new(),
        }
    }

    /// The slot holds plain data that stays consistent even if a holder panicked.
    fn lock(&self) -> MutexGuard<'_, Slot> {
        self.slot.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Decodes one message over the newest frame, or counts it as malformed (the decoder
    /// checks everything before it writes a pixel, so a bad message leaves the frame whole).
    fn deliver(&self, payload: &[u8]) {
        let mut slot = self.lock();
        let Slot {
            image,
            fresh,
            malformed,
            first_error,
        } = &mut *slot;
        match decode_frame_into(payload, &mut image.view_mut()) {
            Ok(header) => {
                *fresh = Some(header);
                drop(slot);
                self.arrived.notify_one();
            }
            Err(e) => {
                *malformed += 1;
                first_error.get_or_insert_with(|| e.to_string());
            }
        }
    }

    /// Forgets what arrived (on close, so that a reopened camera starts from new frames).
    fn clear(&self) {
        let mut slot = self.lock();
        slot.fresh = None;
        slot.malformed = 0;
        slot.first_error = None;
    }

    /// The malformed messages since the last report, if there were any and no frame is
    /// waiting; else waits at most `timeout` for a frame and copies it into `image`.
    fn take(
        &self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Option<FrameHeader>, String> {
        let mut slot = self.lock();
        if slot.fresh.is_none() && slot.malformed > 0 {
            let count = std::mem::take(&mut slot.malformed);
            let first = slot.first_error.take().unwrap_or_default();
            return Err(format!(
                "{count} malformed message(s) skipped, the first: {first}"
            ));
        }
        let (mut slot, _) = self
            .arrived
            .wait_timeout_while(slot, timeout, |slot| slot.fresh.is_none())
            .unwrap_or_else(PoisonError::into_inner);
        let Some(header) = slot.fresh.take() else {
            return Ok(None);
        };
        if image.dim() != slot.image.dim() {
            return Err(format!(
                "the capture buffer is {:?}, the camera's frames {:?} (rows, columns)",
                image.dim(),
                slot.image.dim()
            ));
        }
        image.assign(&slot.image);
        Ok(Some(header))
    }
}

/// Subscribes to `key` on a shared session.
pub struct ZenohCamera {
    session: Arc<zenoh::Session>,
    key: String,
    mailbox: Arc<Mailbox>,
    subscriber: Option<Subscriber<()>>,
}

impl ZenohCamera {
    /// A camera on `key` for frames of `size` = (rows, columns), opened by
    /// [`FrameSource::open`].
    pub fn new(session: Arc<zenoh::Session>, key: &str, size: (usize, usize)) -> Self {
        Self {
            session,
            key: key.to_owned(),
            mailbox: Arc::new(Mailbox::new(size)),
            subscriber: None,
        }
    }
}

impl FrameSource for ZenohCamera {
    fn name(&self) -> String {
        format!("zenoh:{}", self.key)
    }

    fn open(&mut self) -> Result<(), CameraError> {
        let mailbox = self.mailbox.clone();
        let subscriber = self
            .session
            .declare_subscriber(self.key.clone())
            .callback(move |sample| mailbox.deliver(&sample.payload().to_bytes()))
            .wait()
            .map_err(|e| CameraError::Open {
                source_name: self.name(),
                reason: e.to_string(),
            })?;
        self.subscriber = Some(subscriber);
        Ok(())
    }

    fn close(&mut self) {
        if let Some(subscriber) = self.subscriber.take()
            && let Err(e) = subscriber.undeclare().wait()
        {
            tracing::debug!("undeclaring the camera subscriber: {e}");
        }
        self.mailbox.clear();
    }

    fn capture(
        &mut self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Capture, CameraError> {
        if self.subscriber.is_none() {
            return Err(CameraError::Lost {
                source_name: self.name(),
                reason: "not open".to_owned(),
            });
        }
        match self.mailbox.take(image, timeout) {
            Ok(Some(header)) => Ok(Capture::Frame {
                capture_unix_ns: Some(header.capture_time_unix_ns).filter(|&ns| ns > 0),
            }),
            Ok(None) => Ok(Capture::Nothing),
            Err(reason) => Err(CameraError::Malformed {
                source_name: self.name(),
                reason,
            }),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::wire::{FrameEncoding, encode_frame};

    fn frame(value: f32, sequence: u64) -> Vec<u8> {
        let header = FrameHeader {
            width: 3,
            height: 2,
            encoding: FrameEncoding::F32,
            sequence,
            capture_time_unix_ns: 1000 + sequence,
        };
        let mut bytes = Vec::new();
        encode_frame(
            &header,
            &Array2::from_elem((2, 3), value).view(),
            &mut bytes,
        );
        bytes
    }

    #[test]
    fn garbage_after_a_frame_does_not_displace_it() {
        let mailbox = Mailbox::new((2, 3));
        mailbox.deliver(&frame(0.25, 1));
        let wrong_size = {
            let header = FrameHeader {
                width: 4,
                height: 2,
                encoding: FrameEncoding::F32,
                sequence: 9,
                capture_time_unix_ns: 9,
            };
            let mut bytes = Vec::new();
            encode_frame(&header, &Array2::zeros((2, 4)).view(), &mut bytes);
            bytes
        };
        for _ in 0..1000 {
            mailbox.deliver(b"junk");
            mailbox.deliver(&wrong_size);
        }
        let mut image = Array2::zeros((2, 3));
        let header = mailbox.take(&mut image, Duration::ZERO).unwrap().unwrap();
        assert_eq!(header.sequence, 1);
        assert!(image.iter().all(|&v| v == 0.25));
        // The garbage is reported once, counted, with the first reason.
        let report = mailbox.take(&mut image, Duration::ZERO).unwrap_err();
        assert!(
            report.starts_with("2000 malformed message(s) skipped"),
            "{report}"
        );
        assert!(
            report.contains("shorter than the 32-byte header"),
            "{report}"
        );
        assert_eq!(mailbox.take(&mut image, Duration::ZERO), Ok(None));
    }

    #[test]
    fn the_newest_frame_wins_and_is_taken_once() {
        let mailbox = Mailbox::new((2, 3));
        mailbox.deliver(&frame(0.25, 1));
        mailbox.deliver(&frame(0.5, 2));
        let mut image = Array2::zeros((2, 3));
        let header = mailbox.take(&mut image, Duration::ZERO).unwrap().unwrap();
        assert_eq!((header.sequence, header.capture_time_unix_ns), (2, 1002));
        assert!(image.iter().all(|&v| v == 0.5));
        assert_eq!(mailbox.take(&mut image, Duration::ZERO), Ok(None));
        mailbox.deliver(&frame(0.75, 3));
        mailbox.clear();
        assert_eq!(mailbox.take(&mut image, Duration::ZERO), Ok(None));
    }

    #[test]
    fn a_frame_wakes_a_waiting_capture() {
        let mailbox = Arc::new(Mailbox::new((2, 3)));
        let sender = {
            let mailbox = mailbox.clone();
            std::thread::spawn(move || {
                std::thread::sleep(Duration::from_millis(50));
                mailbox.deliver(&frame(1.0, 7));
            })
        };
        let mut image = Array2::zeros((2, 3));
        let started = std::time::Instant::now();
        let header = mailbox.take(&mut image, Duration::from_secs(10)).unwrap();
        assert_eq!(header.map(|h| h.sequence), Some(7));
        assert!(started.elapsed() < Duration::from_secs(5));
        sender.join().unwrap();
    }

    #[test]
    fn a_capture_buffer_of_another_size_is_an_error_not_a_panic() {
        let mailbox = Mailbox::new((2, 3));
        mailbox.deliver(&frame(0.25, 1));
        let mut image = Array2::zeros((3, 3));
        let error = mailbox.take(&mut image, Duration::ZERO).unwrap_err();
        assert!(error.contains("(3, 3)"), "{error}");
    }
}
