//! The control loop when the plant fails: a plant that fails on its Nth duty write (what a
//! real device does when its sysfs write errors), wrapped around the simulator. The loop
//! latches the `PlantWrite` fault, says so in an event, switches the servo off, ramps the
//! duty to the safe value without a step, refuses motion until `reset`, and keeps ticking.
//! Counted in simulated ticks (`run_ticks`), so the machine's load does not matter.

use pas_core::stage::{Command, FaultKind, PlantFacts, Stage, StageConfig, StageEvent};
use pas_core::Axes;
use pas_daemon::control::{ControlEnds, ControlLoop, ControlMsg, LoopConfig, Outgoing};
use pas_daemon::wire::error_code;
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::{Plant, PlantError, PlantErrorKind};
use pas_protocol::ErrorCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// The simulator with an injected write failure: write number `fail_on` (1-based; 0 = never)
/// fails, the others go through and are recorded.
struct FailingPlant {
    inner: SimPlant,
    writes: Arc<AtomicU64>,
    fail_on: Arc<AtomicU64>,
    written: Arc<Mutex<Vec<Axes<f64>>>>,
}

impl Plant for FailingPlant {
    fn read_positions(&mut self) -> Result<Axes<f64>, PlantError> {
        self.inner.read_positions()
    }
    fn write_duties(&mut self, duty: Axes<f64>) -> Result<(), PlantError> {
        let n = self.writes.fetch_add(1, Ordering::SeqCst) + 1;
        if n == self.fail_on.load(Ordering::SeqCst) {
            return Err(PlantError::new(
                PlantErrorKind::Write,
                Some(1),
                "injected: write of pwm1/duty_cycle failed",
            ));
        }
        self.written.lock().unwrap().push(duty);
        self.inner.write_duties(duty)
    }
    fn facts(&self) -> PlantFacts {
        self.inner.facts()
    }
    fn name(&self) -> &'static str {
        "failing-sim"
    }
}

/// A command's sequence number and the stage's verdict (its error code).
type Verdict = (u64, Result<(), ErrorCode>);

struct Rig {
    lp: ControlLoop,
    ends: ControlEnds,
    writes: Arc<AtomicU64>,
    fail_on: Arc<AtomicU64>,
    written: Arc<Mutex<Vec<Axes<f64>>>>,
    seq: u64,
}

impl Rig {
    fn new() -> Rig {
        let period_ns = 100_000;
        let writes = Arc::new(AtomicU64::new(0));
        let fail_on = Arc::new(AtomicU64::new(0));
        let written = Arc::new(Mutex::new(Vec::new()));
        let inner = SimPlant::new(&SimConfig::default(), 1e-4, 5);
        let facts = inner.facts();
        let plant = FailingPlant {
            inner,
            writes: writes.clone(),
            fail_on: fail_on.clone(),
            written: written.clone(),
        };
        let (lp, ends) = ControlLoop::new(
            Box::new(plant),
            Stage::new(&StageConfig::default(), facts, 5),
            LoopConfig {
                period_ns,
                stall_fault_ns: None,
                sample_ring: 1024,
            },
        );
        Rig {
            lp,
            ends,
            writes,
            fail_on,
            written,
            seq: 0,
        }
    }

    fn send(&mut self, cmd: Command) -> u64 {
        self.seq += 1;
        self.ends
            .commands
            .push(ControlMsg {
                seq: self.seq,
                cmd: cmd.into(),
            })
            .expect("command ring has room");
        self.seq
    }

    /// Drains the out ring: events, and the verdict of each command by sequence number.
    fn drain(&mut self) -> (Vec<StageEvent>, Vec<Verdict>) {
        let mut events = Vec::new();
        let mut replies = Vec::new();
        while let Some(o) = self.ends.out.pop() {
            match o {
                Outgoing::Event { event, .. } => events.push(event),
                Outgoing::Reply { seq, result, .. } => {
                    replies.push((seq, result.map_err(|e| error_code(&e))))
                }
            }
        }
        while self.ends.samples.pop().is_some() {}
        (events, replies)
    }
}

#[test]
fn a_failed_duty_write_latches_plant_write_and_ramps_to_the_safe_duty() {
    let mut r = Rig::new();
    r.send(Command::Servo(true));
    r.send(Command::Move {
        target_um: [Some(14.0), Some(4.0)],
    });
    r.lp.run_ticks(15_000);
    let before = r.lp.stage().status();
    assert!(before.servo && before.fault.is_none(), "{before:?}");
    let safe = r.lp.stage().plant_facts().safe_duty;
    assert!(
        (before.duty[0] - safe[0]).abs() > 0.1,
        "the duty must start away from the safe value: {:?}",
        before.duty
    );
    r.drain();

    // The next write fails.
    r.fail_on
        .store(r.writes.load(Ordering::SeqCst) + 1, Ordering::SeqCst);
    let from = r.written.lock().unwrap().len();
    r.lp.run_ticks(1);
    let st = r.lp.stage().status();
    assert_eq!(st.fault, Some(FaultKind::PlantWrite), "{st:?}");
    assert!(!st.servo);
    // The event leaves with the next tick (one event per tick).
    r.lp.run_ticks(1);
    let (events, _) = r.drain();
    assert_eq!(events, vec![StageEvent::Fault(FaultKind::PlantWrite)]);

    // Motion is refused while faulted; the loop keeps ticking and ramps the duty.
    let refused = r.send(Command::Move {
        target_um: [Some(10.0), None],
    });
    r.lp.run_ticks(20_000);
    let (_, replies) = r.drain();
    assert_eq!(replies, vec![(refused, Err(ErrorCode::Fault))]);
    let written = r.written.lock().unwrap()[from..].to_vec();
    assert_eq!(written.len(), 20_001, "every later tick wrote a duty");
    // The ramp starts where the servo left the duty (the duty of the failed write, one servo
    // step from the last one written) and moves at the configured rate.
    let last_before = r.written.lock().unwrap()[from - 1];
    for a in 0..2 {
        assert!(
            (written[0][a] - last_before[a]).abs() < 0.01,
            "a jump at the fault: {last_before:?} to {:?}",
            written[0]
        );
    }
    let rate = StageConfig::default().safe_ramp_duty_per_s * 1e-4;
    let mut last = written[0];
    for (k, d) in written.iter().enumerate() {
        for a in 0..2 {
            assert!(
                (d[a] - last[a]).abs() <= rate + 1e-12,
                "write {k}: a step from {last:?} to {d:?}"
            );
            assert!((0.0..=1.0).contains(&d[a]));
        }
        last = *d;
    }
    assert_eq!(*written.last().unwrap(), safe, "ends at the safe duty");
    assert!(r.lp.stage().at_safe_duty());

    // Reset clears it; the servo can be switched on again and the stage moves.
    let reset = r.send(Command::Reset);
    let on = r.send(Command::Servo(true));
    r.lp.run_ticks(10);
    let (_, replies) = r.drain();
    assert_eq!(replies, vec![(reset, Ok(())), (on, Ok(()))]);
    let st = r.lp.stage().status();
    assert!(st.fault.is_none() && st.servo, "{st:?}");
}
