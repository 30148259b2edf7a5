//! `mavlink_stream`: incoming MAVLink bytes through the receive path of
//! `onboard::mavlink_link`: mavlink's `MavlinkReader` reading raw frames of any version (what
//! the link's transports run), `Received::decode` (the link without signing), then
//! `LinkTracker::handle_read`, the step the receiver thread applies to every read.
//!
//! The input is a few settings (UDP or serial, the configured target ids, the heartbeat
//! timeout), then operations: raw bytes, MAVLink 2 and 1 frames built with a valid CRC from
//! fuzzed header fields and payloads (so payload decoding is reached), datagram ends, read
//! timeouts and clock jumps. UDP reads deliver one datagram each, cut to the reader's
//! buffer as `recv_from` does; serial reads deliver any split.
//!
//! Beyond never panicking, after every read: a tracked autopilot has real (non-broadcast)
//! ids, the configured ones if any; once learned they never change; the link state agrees
//! with the heartbeat's age; and the error counters never exceed the reads.

use std::collections::VecDeque;
use std::io::{self, Read};
use std::time::{Duration, Instant};

use asternav_core::onboard::mavlink_link::{
    LinkState, LinkTracker, ReadMode, ReadOutcome, Received,
};
use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MavlinkReader, Message, calculate_crc};

use crate::input::Input;

/// Message ids the frames mostly carry: HEARTBEAT first (it drives the state), then
/// messages with enums, bitmasks, arrays, strings and extensions.
const MESSAGE_IDS: [u32; 12] = [0, 0, 0, 1, 22, 30, 33, 76, 77, 84, 253, 330];

/// The most reads one input may take, so that no input runs for long.
const MAX_READS: u64 = 10_000;

/// What one read of the emulated socket or port returns.
enum Arrival {
    Bytes(Vec<u8>),
    /// The read timeout passes with nothing received.
    Timeout,
    /// The read times out after the clock jumped this far.
    ClockJump(Duration),
}

/// The socket or port the link reads.
struct Link {
    mode: ReadMode,
    arrivals: VecDeque<Arrival>,
    elapsed: Duration,
}

impl Read for Link {
    fn read(&mut self, buffer: &mut [u8]) -> io::Result<usize> {
        match self.arrivals.pop_front() {
            None => Ok(0),
            Some(Arrival::Timeout) => Err(io::ErrorKind::TimedOut.into()),
            Some(Arrival::ClockJump(jump)) => {
                self.elapsed += jump;
                Err(io::ErrorKind::TimedOut.into())
            }
            Some(Arrival::Bytes(bytes)) => {
                let count = bytes.len().min(buffer.len());
                buffer[..count].copy_from_slice(&bytes[..count]);
                // A serial port keeps what did not fit; a datagram's rest is lost.
                if self.mode == ReadMode::Serial && count < bytes.len() {
                    self.arrivals
                        .push_front(Arrival::Bytes(bytes[count..].to_vec()));
                }
                Ok(count)
            }
        }
    }
}

/// A MAVLink 2 frame: fuzzed flags, ids, message id and payload; a valid CRC.
fn frame_v2(input: &mut Input<'_>, out: &mut Vec<u8>) {
    let incompat_flags = input.u8();
    let compat_flags = input.u8();
    let sequence = input.u8();
    let system_id = if incompat_flags & 0x02 != 0 {
        input.u32().to_le_bytes().to_vec()
    } else {
        vec![input.u8()]
    };
    let component_id = input.u8();
    let message_id = message_id(input, 0xFF_FFFF);
    let payload_len = input.u8();
    let payload = input.take(usize::from(payload_len));
    let start = out.len();
    out.extend_from_slice(&[
        0xFD,
        payload.len() as u8,
        incompat_flags,
        compat_flags,
        sequence,
    ]);
    out.extend_from_slice(&system_id);
    out.push(component_id);
    out.extend_from_slice(&message_id.to_le_bytes()[..3]);
    out.extend_from_slice(payload);
    let crc = calculate_crc(&out[start + 1..], MavMessage::extra_crc(message_id));
    out.extend_from_slice(&crc.to_le_bytes());
    if incompat_flags & 0x01 != 0 {
        out.extend_from_slice(input.take(13));
    }
}

/// A MAVLink 1 frame with a valid CRC.
fn frame_v1(input: &mut Input<'_>, out: &mut Vec<u8>) {
    let header = [input.u8(), input.u8(), input.u8()];
    let message_id = message_id(input, 0xFF);
    let payload_len = input.u8();
    let payload = input.take(usize::from(payload_len));
    let start = out.len();
    out.extend_from_slice(&[0xFE, payload.len() as u8]);
    out.extend_from_slice(&header);
    out.push(message_id as u8);
    out.extend_from_slice(payload);
    let crc = calculate_crc(&out[start + 1..], MavMessage::extra_crc(message_id));
    out.extend_from_slice(&crc.to_le_bytes());
}

/// Mostly a known message id, sometimes any id up to `max`.
fn message_id(input: &mut Input<'_>, max: u32) -> u32 {
    let selector = input.u8();
    match MESSAGE_IDS.get(usize::from(selector)) {
        Some(&id) => id,
        None if selector < 0xC0 => MESSAGE_IDS[usize::from(selector) % MESSAGE_IDS.len()],
        None => input.u32() & max,
    }
}

fn arrivals(input: &mut Input<'_>, mode: ReadMode) -> VecDeque<Arrival> {
    let mut arrivals = VecDeque::new();
    let mut datagram = Vec::new();
    while !input.is_empty() {
        match input.u8() % 6 {
            0 => {
                let count = usize::from(input.u8());
                datagram.extend_from_slice(input.take(count));
            }
            1 => frame_v2(input, &mut datagram),
            2 => frame_v1(input, &mut datagram),
            // An empty datagram is sent too: it reads as end of stream on UDP.
            3 => arrivals.push_back(Arrival::Bytes(std::mem::take(&mut datagram))),
            4 => arrivals.push_back(Arrival::Timeout),
            _ => arrivals.push_back(Arrival::ClockJump(Duration::from_millis(u64::from(
                input.u16(),
            )))),
        }
        // A serial port has no datagrams: each piece arrives as written.
        if mode == ReadMode::Serial && !datagram.is_empty() {
            arrivals.push_back(Arrival::Bytes(std::mem::take(&mut datagram)));
        }
    }
    if !datagram.is_empty() {
        arrivals.push_back(Arrival::Bytes(datagram));
    }
    arrivals
}

/// Feeds the stream `data` describes to a tracker; panics when a promise breaks.
pub fn run(data: &[u8]) {
    let mut input = Input::new(data);
    let settings = input.u8();
    let mode = if settings & 1 == 0 {
        ReadMode::Udp
    } else {
        ReadMode::Serial
    };
    // Mostly "take the first autopilot heard" (0), as the default config does.
    let target = |byte: u8| if byte & 0x80 == 0 { 0 } else { byte & 0x7F };
    let (target_system, target_component) = (target(input.u8()), target(input.u8()));
    let heartbeat_timeout_s = 0.1 + f32::from(input.u8()) * 0.25;
    let link = Link {
        mode,
        arrivals: arrivals(&mut input, mode),
        elapsed: Duration::ZERO,
    };
    let mut reader = MavlinkReader::new(link);
    let mut tracker = LinkTracker::new(target_system, target_component);
    let start = Instant::now();
    let mut learned: Option<(u8, u8)> = None;
    for reads in 1..=MAX_READS {
        let read = reader
            .read_any_raw_message::<MavMessage>()
            .map(|frame| Received::decode(&frame));
        let source = reader.get_ref();
        let now = start + source.elapsed;
        let at_end = source.arrivals.is_empty()
            && matches!(&read, Err(MessageReadError::Io(e)) if e.kind() == io::ErrorKind::UnexpectedEof);
        let outcome = tracker.handle_read(read, mode, now);
        if let ReadOutcome::Failed(error) = &outcome {
            assert!(!error.to_string().is_empty());
        }
        let status = tracker.status(now, heartbeat_timeout_s);
        assert!(
            status.parse_errors + status.io_errors <= reads,
            "more errors than reads: {status:?}"
        );
        match (status.link, status.last_heartbeat_age_s) {
            (LinkState::NeverSeen, None) => {
                assert!(!status.armed, "armed before any heartbeat");
                assert_eq!(
                    (status.system_id, status.component_id),
                    (target_system, target_component)
                );
            }
            (LinkState::Alive, Some(age_s)) => assert!(age_s <= heartbeat_timeout_s),
            (LinkState::Lost, Some(age_s)) => assert!(age_s > heartbeat_timeout_s),
            (link, age_s) => panic!("link {link:?} with heartbeat age {age_s:?}"),
        }
        if status.link != LinkState::NeverSeen {
            let ids = (status.system_id, status.component_id);
            assert!(
                ids.0 != 0 && ids.1 != 0,
                "tracks an autopilot with a broadcast id: {status:?}"
            );
            for (want, got) in [(target_system, ids.0), (target_component, ids.1)] {
                assert!(want == 0 || want == got, "tracks {ids:?}, not the target");
            }
            assert_eq!(*learned.get_or_insert(ids), ids, "switched autopilots");
        }
        if at_end {
            return;
        }
    }
}
