//! Subscribers: typed (verified root read in place) and raw (bytes of any topic).

use crate::activity::Activity;
use crate::bus::{Bus, Fb, Ipc, PubSubService, Registry, TopicOptions, update_all};
use crate::error::{BusError, ipc};
use crate::publisher::RawMarker;
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::sample::Sample;
use iceoryx2::service::port_factory::PortFactory as _;
use iceoryx2::service::port_factory::event;
use nfslam_msgs::{HeaderView, Topic, TopicInfo};
use std::marker::PhantomData;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// A received message, still in shared memory.
pub struct Received<M: std::fmt::Debug + 'static> {
    sample: Sample<Ipc, Fb<M>, ()>,
}

impl<M: std::fmt::Debug + 'static> std::fmt::Debug for Received<M> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Received")
            .field("len", &self.bytes().len())
            .finish()
    }
}

impl<M: std::fmt::Debug + 'static> Received<M> {
    /// The message bytes in shared memory.
    pub fn bytes(&self) -> &[u8] {
        self.sample.payload_bytes()
    }
}

impl<T: Topic> Received<T> {
    /// The root table, read in place (verified when it was received).
    pub fn root(&self) -> T::Root<'_> {
        T::root(self.bytes()).expect("verified on receive")
    }
}

struct Port<M: std::fmt::Debug + 'static> {
    info: &'static TopicInfo,
    service_name: String,
    service: PubSubService<M>,
    subscriber: IoxSubscriber<Ipc, Fb<M>, ()>,
    _event: event::PortFactory<Ipc>,
    listener: Listener<Ipc>,
    activity: Arc<Activity>,
    publishers: Registry,
}

impl<M: std::fmt::Debug + 'static> Port<M> {
    fn new(bus: &Bus, info: &'static TopicInfo, opts: &TopicOptions) -> Result<Self, BusError> {
        let service_name = bus.service_name(info.name);
        let service = bus.pubsub::<M>(info, opts)?;
        // Without an explicit request iceoryx2 hands a new reader every kept message.
        let subscriber = service
            .subscriber_builder()
            .buffer_size(opts.subscriber_buffer)
            .history_request(opts.history.min(opts.subscriber_buffer))
            .create()
            .map_err(|e| ipc("create subscriber", &service_name, e))?;
        let event = bus.event(info)?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| ipc("create listener", &service_name, e))?;
        Ok(Self {
            info,
            service_name,
            service,
            subscriber,
            _event: event,
            listener,
            activity: Arc::clone(bus.activity()),
            publishers: bus.registry(),
        })
    }

    /// Takes one sample if there is one, verifying it as the topic's schema.
    fn try_take(&self) -> Result<Option<(Received<M>, HeaderView)>, BusError> {
        let Some(sample) = self
            .subscriber
            .receive()
            .map_err(|e| ipc("receive", &self.service_name, e))?
        else {
            return Ok(None);
        };
        self.activity.step();
        let received = Received { sample };
        let header =
            (self.info.header_of)(received.bytes()).map_err(|e| BusError::InvalidPayload {
                topic: self.info.name.into(),
                schema: self.info.schema_name.into(),
                detail: e.to_string(),
            })?;
        Ok(Some((received, header)))
    }

    fn recv_timeout(
        &self,
        timeout: Duration,
    ) -> Result<Option<(Received<M>, HeaderView)>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(r) = self.try_take()? {
                return Ok(Some(r));
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            update_all(&self.publishers);
            let waited = {
                let _waiting = self.activity.wait_guard();
                self.listener.timed_wait(|_| {}, deadline - now)
            };
            if let Err(e) = waited {
                // A signal (e.g. SIGTERM asking us to drain) interrupts the wait: not an error.
                if !interrupted(&e) {
                    return Err(ipc("wait", &self.service_name, e));
                }
                return self.try_take();
            }
        }
    }
}

/// Receives messages of topic `T`.
pub struct Subscriber<T: Topic> {
    port: Port<T>,
    _t: PhantomData<T>,
}

impl<T: Topic> std::fmt::Debug for Subscriber<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Subscriber")
            .field("topic", &T::INFO.name)
            .finish()
    }
}

impl<T: Topic> Subscriber<T> {
    /// Subscribes to topic `T` of the bus's run.
    pub fn new(bus: &Bus, opts: &TopicOptions) -> Result<Self, BusError> {
        Ok(Self {
            port: Port::new(bus, T::INFO, opts)?,
            _t: PhantomData,
        })
    }

    /// Subscribes with the topic's default options; a restarted service (incarnation > 0)
    /// also asks every publisher for the messages it kept (its predecessor may have held them
    /// unfinished).
    pub fn with_defaults(bus: &Bus) -> Result<Self, BusError> {
        let mut opts = TopicOptions::for_topic(T::INFO);
        if bus.incarnation() > 0 {
            opts.subscriber_buffer = crate::bus::MAX_READER_BUFFER;
            opts.history = crate::bus::MAX_HISTORY.min(opts.subscriber_buffer);
        }
        Self::new(bus, &opts)
    }

    /// The next message if one is waiting.
    pub fn try_recv(&self) -> Result<Option<(Received<T>, HeaderView)>, BusError> {
        self.port.try_take()
    }

    /// Number of processes publishing this topic right now.
    pub fn publishers(&self) -> usize {
        self.port.service.dynamic_config().number_of_publishers()
    }

    /// The next message, sleeping on the topic's event up to `timeout`.
    pub fn recv_timeout(
        &self,
        timeout: Duration,
    ) -> Result<Option<(Received<T>, HeaderView)>, BusError> {
        self.port.recv_timeout(timeout)
    }
}

/// Receives verified messages of any topic as bytes (the recorder, replay).
pub struct RawSubscriber {
    port: Port<RawMarker>,
}

impl std::fmt::Debug for RawSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RawSubscriber")
            .field("topic", &self.port.info.name)
            .finish()
    }
}

impl RawSubscriber {
    /// Subscribes to a topic given by its registry entry.
    pub fn new(bus: &Bus, info: &'static TopicInfo, opts: &TopicOptions) -> Result<Self, BusError> {
        Ok(Self {
            port: Port::new(bus, info, opts)?,
        })
    }

    /// The topic.
    pub fn info(&self) -> &'static TopicInfo {
        self.port.info
    }

    /// The next message if one is waiting.
    pub fn try_recv(&self) -> Result<Option<(Received<RawMarker>, HeaderView)>, BusError> {
        self.port.try_take()
    }

    /// The next message, sleeping on the topic's event up to `timeout`.
    pub fn recv_timeout(
        &self,
        timeout: Duration,
    ) -> Result<Option<(Received<RawMarker>, HeaderView)>, BusError> {
        self.port.recv_timeout(timeout)
    }
}

/// Sleeps until anything is published in the run, or `timeout` passes (multi-topic readers).
/// While it sleeps the process counts as waiting (not stuck), and before it sleeps the
/// process's idle publishers hand their kept messages to readers that joined meanwhile.
pub struct RunWaiter {
    _event: event::PortFactory<Ipc>,
    listener: Listener<Ipc>,
    activity: Arc<Activity>,
    publishers: Registry,
}

impl std::fmt::Debug for RunWaiter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RunWaiter").finish()
    }
}

impl RunWaiter {
    /// Listens to the run-wide wake-up event of the bus's run.
    pub fn new(bus: &Bus) -> Result<Self, BusError> {
        let event = bus.wake_event()?;
        let listener = event
            .listener_builder()
            .create()
            .map_err(|e| ipc("create listener", bus.prefix(), e))?;
        Ok(Self {
            _event: event,
            listener,
            activity: Arc::clone(bus.activity()),
            publishers: bus.registry(),
        })
    }

    /// Sleeps until a publish happens in the run or `timeout` passes; true when woken.
    pub fn wait(&self, timeout: Duration) -> Result<bool, BusError> {
        update_all(&self.publishers);
        let _waiting = self.activity.wait_guard();
        match self.listener.timed_wait(|_| {}, timeout) {
            Ok(n) => Ok(n > 0),
            // A signal (e.g. SIGTERM asking us to drain) interrupts the wait: not an error.
            Err(e) if interrupted(&e) => Ok(true),
            Err(e) => Err(ipc("wait", "run wake event", e)),
        }
    }
}

/// Whether a listener wait ended because a signal arrived.
pub(crate) fn interrupted(e: &impl std::fmt::Debug) -> bool {
    format!("{e:?}").contains("Interrupt")
}
