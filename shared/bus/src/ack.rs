//! Acknowledgements: a tiny control channel carrying frame ids (lockstep playback). It is
//! not a data topic and is not recorded.

use crate::activity::Activity;
use crate::bus::{Bus, Ipc, Registry, update_all};
use crate::error::{BusError, ipc};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher as IoxPublisher;
use iceoryx2::port::subscriber::Subscriber as IoxSubscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct AckService {
    name: String,
    pubsub: publish_subscribe::PortFactory<Ipc, u64, ()>,
    event: event::PortFactory<Ipc>,
}

fn open(bus: &Bus, channel: &str) -> Result<AckService, BusError> {
    let name = format!("{}/control/{channel}", bus.prefix());
    let service_name = |n: &str| {
        ServiceName::new(n).map_err(|e| BusError::InvalidName {
            name: n.to_string(),
            reason: format!("{e:?}"),
        })
    };
    let pubsub = bus
        .node
        .service_builder(&service_name(&name)?)
        .publish_subscribe::<u64>()
        .enable_safe_overflow(true)
        .subscriber_max_buffer_size(64)
        .history_size(1)
        .open_or_create()
        .map_err(|e| ipc("open ack service", &name, e))?;
    let event_name = format!("{name}/event");
    let event = bus
        .node
        .service_builder(&service_name(&event_name)?)
        .event()
        .open_or_create()
        .map_err(|e| ipc("open ack event", &event_name, e))?;
    Ok(AckService {
        name,
        pubsub,
        event,
    })
}

/// Sends acknowledgements (e.g. "frame k recorded").
pub struct AckPublisher {
    service: AckService,
    publisher: std::rc::Rc<IoxPublisher<Ipc, u64, ()>>,
    notifier: Notifier<Ipc>,
}

impl std::fmt::Debug for AckPublisher {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AckPublisher")
            .field("channel", &self.service.name)
            .finish()
    }
}

impl AckPublisher {
    /// Opens the control channel `channel` of the bus's run for sending.
    pub fn new(bus: &Bus, channel: &str) -> Result<Self, BusError> {
        let service = open(bus, channel)?;
        let publisher = service
            .pubsub
            .publisher_builder()
            .create()
            .map_err(|e| ipc("create ack publisher", &service.name, e))?;
        let notifier = service
            .event
            .notifier_builder()
            .create()
            .map_err(|e| ipc("create ack notifier", &service.name, e))?;
        // The channel keeps the last acknowledgement for a reader that joins late (a restarted
        // player): the process's idle loop hands it over (see `Bus::update_connections`).
        let publisher = std::rc::Rc::new(publisher);
        let weak: std::rc::Weak<dyn iceoryx2::port::update_connections::UpdateConnections> =
            std::rc::Rc::downgrade(&publisher) as _;
        bus.registry().borrow_mut().push(weak);
        Ok(Self {
            service,
            publisher,
            notifier,
        })
    }

    /// Acknowledges `value` (a frame id).
    pub fn ack(&self, value: u64) -> Result<(), BusError> {
        self.publisher
            .send_copy(value)
            .map_err(|e| ipc("send ack", &self.service.name, e))?;
        self.notifier
            .notify()
            .map_err(|e| ipc("notify ack", &self.service.name, e))?;
        Ok(())
    }
}

/// Receives acknowledgements.
pub struct AckSubscriber {
    service: AckService,
    subscriber: IoxSubscriber<Ipc, u64, ()>,
    listener: Listener<Ipc>,
    latest: Option<u64>,
    activity: Arc<Activity>,
    publishers: Registry,
}

impl std::fmt::Debug for AckSubscriber {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AckSubscriber")
            .field("channel", &self.service.name)
            .finish()
    }
}

impl AckSubscriber {
    /// Opens the control channel `channel` of the bus's run for receiving.
    pub fn new(bus: &Bus, channel: &str) -> Result<Self, BusError> {
        let service = open(bus, channel)?;
        let subscriber = service
            .pubsub
            .subscriber_builder()
            .create()
            .map_err(|e| ipc("create ack subscriber", &service.name, e))?;
        let listener = service
            .event
            .listener_builder()
            .create()
            .map_err(|e| ipc("create ack listener", &service.name, e))?;
        Ok(Self {
            service,
            subscriber,
            listener,
            latest: None,
            activity: Arc::clone(bus.activity()),
            publishers: bus.registry(),
        })
    }

    fn drain(&mut self) -> Result<(), BusError> {
        while let Some(s) = self
            .subscriber
            .receive()
            .map_err(|e| ipc("receive ack", &self.service.name, e))?
        {
            let v = *s.payload();
            self.latest = Some(self.latest.map_or(v, |l| l.max(v)));
        }
        Ok(())
    }

    /// The highest acknowledgement received so far.
    pub fn latest(&mut self) -> Result<Option<u64>, BusError> {
        self.drain()?;
        Ok(self.latest)
    }

    /// The last acknowledgement sent on the channel, also one sent before this subscriber
    /// existed (the channel keeps it; the publisher's process hands it over within its next
    /// idle loop): waits up to `timeout` for it, `None` if none was ever sent.
    pub fn last_sent(&mut self, timeout: Duration) -> Result<Option<u64>, BusError> {
        let deadline = Instant::now() + timeout;
        loop {
            self.drain()?;
            if self.latest.is_some() || Instant::now() >= deadline {
                return Ok(self.latest);
            }
            let _waiting = self.activity.wait_guard();
            let _ = self.listener.timed_wait(|_| {}, Duration::from_millis(20));
        }
    }

    /// Sleeps until an acknowledgement of at least `value` arrived; false on timeout.
    pub fn wait_for(&mut self, value: u64, timeout: Duration) -> Result<bool, BusError> {
        self.wait_until(value, Some(timeout), || false)
    }

    /// Sleeps until an acknowledgement of at least `value` arrived (true), `timeout` passed
    /// (`None`: never) or `stop` returns true (both false). `stop` is asked at least every
    /// 100 ms.
    pub fn wait_until(
        &mut self,
        value: u64,
        timeout: Option<Duration>,
        stop: impl Fn() -> bool,
    ) -> Result<bool, BusError> {
        let deadline = timeout.map(|t| Instant::now() + t);
        loop {
            self.drain()?;
            if self.latest.is_some_and(|l| l >= value) {
                return Ok(true);
            }
            let now = Instant::now();
            if deadline.is_some_and(|d| now >= d) || stop() {
                return Ok(false);
            }
            update_all(&self.publishers);
            let slice = deadline.map_or(Duration::from_millis(100), |d| {
                (d - now).min(Duration::from_millis(100))
            });
            let waited = {
                let _waiting = self.activity.wait_guard();
                self.listener.timed_wait(|_| {}, slice)
            };
            if let Err(e) = waited
                && !crate::subscriber::interrupted(&e)
            {
                return Err(ipc("wait ack", &self.service.name, e));
            }
        }
    }
}
