//! The Zenoh camera: `ANFR` frames (see [`crate::wire`]) from a simulator or a
//! remote camera. The subscriber keeps only the newest sample, so a slow loop skips stale
//! frames instead of queueing them.

use std::sync::Arc;
use std::time::Duration;

use ndarray::Array2;
use zenoh::Wait;
use zenoh::handlers::{RingChannel, RingChannelHandler};
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

use super::{CameraError, Capture, FrameSource};
use crate::wire::decode_frame_into;

/// Subscribes to `key` on a shared session.
pub struct ZenohCamera {
    session: Arc<zenoh::Session>,
    key: String,
    subscriber: Option<Subscriber<RingChannelHandler<Sample>>>,
}

impl ZenohCamera {
    /// A camera on `key`, opened by [`FrameSource::open`].
    pub fn new(session: Arc<zenoh::Session>, key: &str) -> Self {
        Self {
            session,
            key: key.to_owned(),
            subscriber: None,
        }
    }
}

impl FrameSource for ZenohCamera {
    fn name(&self) -> String {
        format!("zenoh:{}", self.key)
    }

    fn open(&mut self) -> Result<(), CameraError> {
        let subscriber = self
            .session
            .declare_subscriber(self.key.clone())
            .with(RingChannel::new(1))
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
    }

    fn capture(
        &mut self,
        image: &mut Array2<f32>,
        timeout: Duration,
    ) -> Result<Capture, CameraError> {
        let lost = |reason: String| CameraError::Lost {
            source_name: format!("zenoh:{}", self.key),
            reason,
        };
        let subscriber = self
            .subscriber
            .as_ref()
            .ok_or_else(|| lost("not open".to_owned()))?;
        let sample = match subscriber.recv_timeout(timeout) {
            Ok(Some(sample)) => sample,
            Ok(None) => return Ok(Capture::Nothing),
            Err(e) => return Err(lost(e.to_string())),
        };
        let payload = sample.payload().to_bytes();
        let header = decode_frame_into(&payload, &mut image.view_mut()).map_err(|e| {
            CameraError::Malformed {
                source_name: self.name(),
                reason: e.to_string(),
            }
        })?;
        Ok(Capture::Frame {
            capture_unix_ns: Some(header.capture_time_unix_ns).filter(|&ns| ns > 0),
        })
    }
}
