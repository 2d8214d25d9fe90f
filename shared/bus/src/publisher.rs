//! Publishers: typed (build in shared memory) and raw (republish recorded bytes verbatim).

use crate::activity::Activity;
use crate::bus::{Bus, DEAD_READER_CHECK, Fb, Ipc, PubSubService, TopicOptions};
use crate::error::{BusError, ipc};
use flatbuffers::{FlatBufferBuilder, WIPOffset};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample_mut_uninit::FlatbufferMemory;
use iceoryx2::service::port_factory::event;
use nfslam_msgs::{Header, HeaderArgs, InputRef, Topic, TopicInfo};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The FlatBuffers builder a publisher hands out: it writes straight into shared memory.
pub type ShmBuilder = FlatBufferBuilder<'static, FlatbufferMemory<Ipc>>;

/// Header fields the caller provides; the publisher adds its sequence number and name.
#[derive(Clone, Copy, Debug, Default)]
pub struct MessageMeta<'a> {
    /// Logical clock (the frame this message belongs to).
    pub frame_id: u64,
    /// Capture stamp in nanoseconds.
    pub stamp_ns: u64,
    /// Inputs consumed since this producer's previous output on this topic.
    pub inputs: &'a [InputRef],
}

/// Marker for raw publishing/subscribing: any topic, bytes only.
#[derive(Debug)]
pub struct RawMarker;

/// Shared machinery of typed and raw publishers.
struct Port<M: std::fmt::Debug + 'static> {
    info: &'static TopicInfo,
    service_name: String,
    service: PubSubService<M>,
    publisher: std::rc::Rc<IoxPublisher<Ipc, Fb<M>, ()>>,
    _event: event::PortFactory<Ipc>,
    notifier: Notifier<Ipc>,
    _wake_event: event::PortFactory<Ipc>,
    wake: Notifier<Ipc>,
    activity: Arc<Activity>,
    /// Bytes zeroed at the end of every loaned builder before a message is built.
    zero_len: usize,
    zeros: Vec<u8>,
}

impl<M: std::fmt::Debug + 'static> Port<M> {
    fn new(bus: &Bus, info: &'static TopicInfo, opts: &TopicOptions) -> Result<Self, BusError> {
        let service_name = bus.service_name(info.name);
        let service = bus.pubsub::<M>(info, opts)?;
        let timeout = opts.delivery_timeout;
        let activity = Arc::clone(bus.activity());
        let handler_activity = Arc::clone(&activity);
        let run = bus.prefix().to_string();
        let topic = info.name;
        let last_check = Mutex::new(Instant::now());
        let publisher = service
            .publisher_builder()
            .initial_reserved_memory(opts.initial_message_bytes)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .set_backpressure_handler(move |b: &BackpressureInfo| {
                if b.retries == 0 {
                    handler_activity.blocked(topic);
                }
                // A reader whose process died never empties its buffer: look for dead nodes of
                // this run every DEAD_READER_CHECK and remove them (that disconnects the reader
                // and ends the wait). A living reader is waited for (backpressure).
                if let Ok(mut last) = last_check.lock()
                    && last.elapsed() >= DEAD_READER_CHECK
                {
                    let (removed, _) = crate::domain::cleanup_dead_nodes_of(&run);
                    if !removed.is_empty() {
                        tracing::warn!(
                            "topic {topic}: removed dead reader node(s) {} of the run",
                            removed.join(", ")
                        );
                    }
                    *last = Instant::now();
                }
                if b.elapsed_time >= timeout {
                    tracing::warn!(
                        "topic {topic}: a reader took no message for {:.1} s; its copy is dropped",
                        b.elapsed_time.as_secs_f64()
                    );
                    handler_activity.undelivered();
                    BackpressureAction::DiscardData
                } else {
                    // A full reader buffer: back off instead of spinning.
                    std::thread::sleep(Duration::from_micros(100));
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| ipc("create publisher", &service_name, e))?;
        let publisher = std::rc::Rc::new(publisher);
        let weak: std::rc::Weak<dyn iceoryx2::port::update_connections::UpdateConnections> =
            std::rc::Rc::downgrade(&publisher) as _;
        bus.registry().borrow_mut().push(weak);
        let event = bus.event(info)?;
        let notifier = event
            .notifier_builder()
            .create()
            .map_err(|e| ipc("create notifier", &service_name, e))?;
        let wake_event = bus.wake_event()?;
        let wake = wake_event
            .notifier_builder()
            .create()
            .map_err(|e| ipc("create notifier", &service_name, e))?;
        Ok(Self {
            info,
            service_name,
            service,
            publisher,
            _event: event,
            notifier,
            _wake_event: wake_event,
            wake,
            activity,
            zero_len: opts.initial_message_bytes.saturating_sub(4096).max(1024),
            zeros: Vec::new(),
        })
    }

    /// Loans a builder whose memory is zeroed over `zero_len` bytes. The FlatBuffers builder
    /// assumes zeroed memory (it leaves padding and absent vtable entries untouched), but
    /// iceoryx2 hands out recycled chunks: without this, vtables would hold garbage and
    /// identical messages would differ in their padding bytes.
    fn loan_zeroed(
        &mut self,
    ) -> Result<iceoryx2::sample_mut_uninit::SampleMutUninit<Ipc, Fb<M>, ()>, BusError> {
        if self.zeros.len() < self.zero_len {
            self.zeros = vec![0; self.zero_len];
        }
        let mut sample = self
            .publisher
            .loan_flatbuffer()
            .map_err(|e| ipc("loan", &self.service_name, e))?;
        let fbb = sample.flatbuffer_builder();
        fbb.create_vector(&self.zeros[..self.zero_len]);
        fbb.reset();
        Ok(sample)
    }

    fn send(
        &self,
        sample: iceoryx2::sample_mut::SampleMut<Ipc, Fb<M>, ()>,
        _seq: u64,
    ) -> Result<(), BusError> {
        let sent = sample.send();
        self.activity.busy();
        sent.map_err(|e| ipc("send", &self.service_name, e))?;
        self.activity.step();
        self.notifier
            .notify()
            .map_err(|e| ipc("notify", &self.service_name, e))?;
        self.wake
            .notify()
            .map_err(|e| ipc("notify", &self.service_name, e))?;
        Ok(())
    }

    fn subscribers(&self) -> usize {
        self.service.dynamic_config().number_of_subscribers()
    }

    fn wait_for_subscribers(&self, n: usize, timeout: Duration) -> bool {
        let _waiting = self.activity.wait_guard();
        let start = Instant::now();
        while self.subscribers() < n {
            if start.elapsed() >= timeout {
                return false;
            }
            std::thread::sleep(Duration::from_millis(2));
        }
        true
    }
}

/// Publishes messages of topic `T`, built directly in shared memory.
pub struct Publisher<T: Topic> {
    port: Port<T>,
    producer: String,
    seq: u64,
}

impl<T: Topic> std::fmt::Debug for Publisher<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Publisher")
            .field("topic", &T::INFO.name)
            .field("seq", &self.seq)
            .finish()
    }
}

impl<T: Topic> Publisher<T> {
    /// Creates a publisher named `producer` (written into every header) for topic `T`.
    pub fn new(bus: &Bus, producer: &str, opts: &TopicOptions) -> Result<Self, BusError> {
        Ok(Self {
            port: Port::new(bus, T::INFO, opts)?,
            producer: producer.to_string(),
            seq: nfslam_msgs::first_seq(bus.incarnation(), bus.lane()),
        })
    }

    /// Creates a publisher with the topic's default options.
    pub fn with_defaults(bus: &Bus, producer: &str) -> Result<Self, BusError> {
        Self::new(bus, producer, &TopicOptions::for_topic(T::INFO))
    }

    /// Sequence number the next message will carry.
    pub fn next_seq(&self) -> u64 {
        self.seq
    }

    /// Number of connected subscribers.
    pub fn subscribers(&self) -> usize {
        self.port.subscribers()
    }

    /// Waits (sleeping) until at least `n` subscribers are connected; false on timeout.
    pub fn wait_for_subscribers(&self, n: usize, timeout: Duration) -> bool {
        self.port.wait_for_subscribers(n, timeout)
    }

    /// Builds one message in shared memory and sends it. `build` receives the builder and the
    /// finished header and returns the root table. Returns the message's sequence number.
    pub fn publish<F>(&mut self, meta: &MessageMeta<'_>, build: F) -> Result<u64, BusError>
    where
        F: FnMut(&mut ShmBuilder, WIPOffset<Header<'static>>) -> WIPOffset<T::Root<'static>>,
    {
        self.prepare(meta, build)?.send()
    }

    /// Builds one message in shared memory without sending it yet (benchmarks stamp the
    /// moment of sending). `build` may be called twice when the message outgrows the
    /// publisher's zeroed memory (see [`Port::loan_zeroed`]).
    pub fn prepare<F>(
        &mut self,
        meta: &MessageMeta<'_>,
        mut build: F,
    ) -> Result<Prepared<'_, T>, BusError>
    where
        F: FnMut(&mut ShmBuilder, WIPOffset<Header<'static>>) -> WIPOffset<T::Root<'static>>,
    {
        let seq = self.seq;
        loop {
            let zeroed = self.port.zero_len;
            let mut sample = self.port.loan_zeroed()?;
            let fbb = sample.flatbuffer_builder();
            let header = build_header(fbb, &self.producer, seq, meta);
            let root = build(fbb, header);
            let sample = sample.assume_init(WIPOffset::new(root.value()));
            let len = sample.payload_bytes().len();
            if len + 64 > zeroed {
                // Part of the message may lie in memory that was not zeroed: build it again
                // in a larger zeroed area (and keep that size for the next messages).
                self.port.zero_len = (len * 2).next_power_of_two();
                tracing::warn!(
                    "topic {}: a {len}-byte message outgrew the {zeroed}-byte initial buffer; raise TopicOptions::initial_message_bytes",
                    self.port.info.name
                );
                drop(sample);
                continue;
            }
            self.seq += 1;
            return Ok(Prepared {
                port: &self.port,
                sample,
                seq,
            });
        }
    }
}

/// A message built in shared memory, not yet sent.
pub struct Prepared<'p, T: Topic> {
    port: &'p Port<T>,
    sample: iceoryx2::sample_mut::SampleMut<Ipc, Fb<T>, ()>,
    seq: u64,
}

impl<T: Topic> std::fmt::Debug for Prepared<'_, T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Prepared").field("seq", &self.seq).finish()
    }
}

impl<T: Topic> Prepared<'_, T> {
    /// The finished message bytes (in shared memory).
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload_bytes()
    }

    /// Sends the message and wakes its readers; returns its sequence number.
    pub fn send(self) -> Result<u64, BusError> {
        self.port.send(self.sample, self.seq).map(|_| self.seq)
    }
}

/// Builds a [`Header`] table (also used by code that builds messages outside the bus).
pub fn build_header<'a, A: flatbuffers::Allocator + 'a>(
    fbb: &mut FlatBufferBuilder<'a, A>,
    producer: &str,
    seq: u64,
    meta: &MessageMeta<'_>,
) -> WIPOffset<Header<'a>> {
    let producer = fbb.create_string(producer);
    let inputs = fbb.create_vector(meta.inputs);
    Header::create(
        fbb,
        &HeaderArgs {
            frame_id: meta.frame_id,
            stamp_ns: meta.stamp_ns,
            seq,
            producer: Some(producer),
            inputs: Some(inputs),
        },
    )
}

const RAW_CHUNK: usize = 4096;

/// A block of bytes pushed verbatim into a FlatBuffers builder (alignment 1).
struct RawChunk<'a>(&'a [u8; RAW_CHUNK]);

impl flatbuffers::Push for RawChunk<'_> {
    type Output = [u8; RAW_CHUNK];

    // SAFETY: the builder hands us `dst` with at least `size()` = RAW_CHUNK bytes; we only
    // copy RAW_CHUNK bytes into it with a bounds-checked safe copy.
    #[allow(unsafe_code)]
    unsafe fn push(&self, dst: &mut [u8], _written_len: usize) {
        dst[..RAW_CHUNK].copy_from_slice(self.0);
    }
}

/// Republishes finished FlatBuffers of any topic byte for byte (MCAP playback and replay).
pub struct RawPublisher {
    port: Port<RawMarker>,
}

impl std::fmt::Debug for RawPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawPublisher")
            .field("topic", &self.port.info.name)
            .finish()
    }
}

impl RawPublisher {
    /// Creates a raw publisher for a topic.
    pub fn new(bus: &Bus, info: &'static TopicInfo, opts: &TopicOptions) -> Result<Self, BusError> {
        Ok(Self {
            port: Port::new(bus, info, opts)?,
        })
    }

    /// Number of connected subscribers.
    pub fn subscribers(&self) -> usize {
        self.port.subscribers()
    }

    /// Waits (sleeping) until at least `n` subscribers are connected; false on timeout.
    pub fn wait_for_subscribers(&self, n: usize, timeout: Duration) -> bool {
        self.port.wait_for_subscribers(n, timeout)
    }

    /// Verifies `bytes` as a message of this topic and sends exactly these bytes.
    pub fn publish(&mut self, bytes: &[u8]) -> Result<(), BusError> {
        let info = self.port.info;
        let bad = |reason: String| BusError::BadRawMessage {
            topic: info.name.into(),
            len: bytes.len(),
            reason,
        };
        let header = (info.header_of)(bytes)
            .map_err(|e| bad(format!("not a valid {}: {e}", info.schema_name)))?;
        if bytes.len() < 8 || !bytes.len().is_multiple_of(4) {
            return Err(bad("length is not a multiple of 4".into()));
        }
        let root_offset = u32::from_le_bytes(bytes[0..4].try_into().expect("4 bytes")) as usize;
        let mut sample = self
            .port
            .publisher
            .loan_flatbuffer()
            .map_err(|e| ipc("loan", &self.port.service_name, e))?;
        let fbb = sample.flatbuffer_builder();
        // The builder grows downwards: pushing the body back to front lays it out in order,
        // every byte written explicitly (recycled chunks are not zeroed).
        let body = &bytes[4..];
        let split = body.len() % RAW_CHUNK;
        let (head, chunks) = body.split_at(split);
        for chunk in chunks.chunks_exact(RAW_CHUNK).rev() {
            fbb.push(RawChunk(chunk.try_into().expect("exact chunk")));
        }
        for &b in head.iter().rev() {
            fbb.push(b);
        }
        let root = WIPOffset::<RawMarker>::new((bytes.len() - root_offset) as u32);
        let sample = sample.assume_init(root);
        if sample.payload_bytes() != bytes {
            return Err(bad("the shared-memory copy differs from the input".into()));
        }
        self.port.send(sample, header.seq)
    }
}
