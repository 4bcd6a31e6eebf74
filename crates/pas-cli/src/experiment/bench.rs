//! [`Bench`]: the daemon's controller ([`Stage`]) closed around the calibrated simulator
//! ([`SimPlant`]) by pas-core's one closed-loop runner ([`ClosedLoop`]), stepped in simulated
//! time, with the procedures the experiments share (calibrate, move, open-loop ramps).

use super::{FIGURE_DECIMATION, OPEN_LOOP_RAMP_DUTY_PER_S, RATE_HZ};
use anyhow::{anyhow, bail, Context, Result};
use pas_core::runner::ClosedLoop;
use pas_core::stage::{Command, CommandError, Stage, StageConfig, StageEvent, Tick};
use pas_core::Axes;
use pas_plant::sim::{SimConfig, SimPlant};
use pas_plant::Plant;

/// The simulated stage and its controller, stepped in simulated time.
pub struct Bench {
    lp: ClosedLoop<SimPlant>,
}

impl Bench {
    /// A bench with the default (calibrated) simulator and `cfg`.
    pub fn new(cfg: &StageConfig, seed: u64) -> Bench {
        Bench::on(cfg, &SimConfig::default(), seed)
    }

    /// A bench with the simulator configured by `sim` and `cfg`.
    pub fn on(cfg: &StageConfig, sim: &SimConfig, seed: u64) -> Bench {
        let dt_s = 1.0 / RATE_HZ;
        let plant = SimPlant::new(sim, dt_s, seed);
        Bench {
            lp: ClosedLoop::new(Stage::new(cfg, plant.facts(), seed), plant, dt_s),
        }
    }

    /// Simulated time, s.
    pub fn t_s(&self) -> f64 {
        self.lp.t_s()
    }

    /// The last measured position, µm.
    pub fn position_um(&self) -> Axes<f64> {
        self.lp.position_um()
    }

    /// The simulator's noise-free, unquantized position, µm.
    pub fn true_position_um(&self) -> Axes<f64> {
        self.lp.plant().true_position_um()
    }

    /// Length of one encoder count, µm: the plant's own
    /// [`PlantFacts::resolution_um`](pas_core::stage::PlantFacts::resolution_um).
    pub fn resolution_um(&self) -> f64 {
        self.lp.plant().facts().resolution_um
    }

    /// The stage.
    pub fn stage(&self) -> &Stage {
        self.lp.stage()
    }

    /// Applies a command; a refusal is an error naming its kind and its message.
    pub fn apply(&mut self, cmd: Command) -> Result<()> {
        let name = format!("{cmd:?}");
        self.lp
            .stage_mut()
            .apply(cmd)
            .map_err(|e| anyhow!("stage refused {name}: {e:?}"))
    }

    /// Applies a command; a refusal is the stage's own error (its message says why).
    pub fn try_apply(&mut self, cmd: Command) -> std::result::Result<(), CommandError> {
        self.lp.stage_mut().apply(cmd)
    }

    /// One control period: read the plant, tick the stage, write the plant.
    pub fn tick(&mut self) -> Tick {
        self.lp.tick()
    }

    /// Runs `seconds` of ticks, calling `f` on each.
    pub fn run_for(&mut self, seconds: f64, f: impl FnMut(&Tick)) {
        self.lp.run_for(seconds, f)
    }

    /// Runs until `f` returns true or `max_s` passes; returns whether `f` did.
    pub fn run_until(&mut self, max_s: f64, mut f: impl FnMut(&Tick) -> bool) -> bool {
        self.lp.run_until(max_s, |t| f(t).then_some(())).is_some()
    }

    /// Switches the servo on and measures the LFFC boundary pairs on the plant (the stage's
    /// `Calibrate`, paper section 2); returns them.
    pub fn calibrate(&mut self) -> Result<Axes<pas_core::lffc::LffcConfig>> {
        self.apply(Command::Servo(true))?;
        self.apply(Command::Calibrate)?;
        let lffc = self.lp.run_until(120.0, |t| match t.event {
            Some(StageEvent::CalibrationDone { lffc, .. }) => Some(lffc),
            _ => None,
        });
        lffc.context("calibration did not finish within 120 s")
    }

    /// A fresh bench with the LFFC calibrated: the starting point of every closed-loop
    /// experiment (as in `examples/train_study.rs`).
    pub fn calibrated(cfg: &StageConfig, seed: u64) -> Result<Bench> {
        Bench::calibrated_on(cfg, &SimConfig::default(), seed)
    }

    /// A fresh bench on the simulator configured by `sim`, with the LFFC calibrated.
    pub fn calibrated_on(cfg: &StageConfig, sim: &SimConfig, seed: u64) -> Result<Bench> {
        let mut b = Bench::on(cfg, sim, seed);
        b.calibrate()?;
        Ok(b)
    }

    /// Uses `comp` as the stage's compensator (a trained one from another bench).
    pub fn load_weights(&mut self, comp: pas_core::compensator::Compensator) -> Result<()> {
        self.lp
            .stage_mut()
            .load_weights(comp)
            .map_err(|e| anyhow!("stage refused the weights: {e:?}"))
    }

    /// Uses `model` as the stage's hysteresis model (the axes it has).
    pub fn load_hysteresis(&mut self, model: pas_core::hysteresis::HysteresisModel) -> Result<()> {
        self.lp
            .stage_mut()
            .load_hysteresis(model)
            .map_err(|e| anyhow!("stage refused the hysteresis model: {e:?}"))
    }

    /// The stage's hysteresis sweep of both axes and the fit, the model loaded, at most
    /// `max_s` of simulated time ([`ClosedLoop::sweep_and_fit`], the default fit settings).
    pub fn sweep_and_fit(&mut self, max_s: f64) -> Result<pas_core::hysteresis::Swept> {
        self.lp
            .sweep_and_fit(max_s, &pas_core::hysteresis::FitConfig::default())
            .map_err(|e| anyhow!("{e} (within {max_s} s)"))
    }

    /// Switches the servo on (in the current mode), moves and waits for `MoveSettled` (at
    /// most `max_s`).
    pub fn move_to(&mut self, target_um: Axes<f64>, max_s: f64) -> Result<()> {
        self.apply(Command::Servo(true))?;
        self.apply(Command::Move {
            target_um: [Some(target_um[0]), Some(target_um[1])],
        })?;
        if !self.run_until(max_s, |t| {
            matches!(t.event, Some(StageEvent::MoveSettled { .. }))
        }) {
            bail!("move to {target_um:?} did not settle within {max_s} s");
        }
        Ok(())
    }

    /// Ramps the duty of `axis` open loop at [`OPEN_LOOP_RAMP_DUTY_PER_S`] towards
    /// `target_um` until the encoder reaches it (or the duty saturates), then holds for
    /// `hold_s`. Records (duty, position) of that axis every tick into `trace`. Returns the
    /// duty at arrival.
    pub fn open_loop_to(
        &mut self,
        axis: usize,
        target_um: f64,
        hold_s: f64,
        trace: &mut Vec<(f64, f64)>,
    ) -> Result<f64> {
        let mut duty = self.stage().status().duty;
        let up = target_um > self.position_um()[axis];
        let step = OPEN_LOOP_RAMP_DUTY_PER_S * self.lp.dt_s() * if up { 1.0 } else { -1.0 };
        let max_ticks = (2.0 / OPEN_LOOP_RAMP_DUTY_PER_S * RATE_HZ) as u64;
        let mut arrived = false;
        for _ in 0..max_ticks {
            let p = self.position_um()[axis];
            if (up && p >= target_um) || (!up && p <= target_um) {
                arrived = true;
                break;
            }
            if (up && duty[axis] >= 1.0) || (!up && duty[axis] <= 0.0) {
                break;
            }
            duty[axis] = (duty[axis] + step).clamp(0.0, 1.0);
            self.apply(Command::Drive { duty })?;
            let t = self.tick();
            trace.push((t.sample.duty[axis], t.sample.position_um[axis]));
        }
        if !arrived && !(0.0..=1.0).contains(&duty[axis]) {
            bail!("open-loop ramp to {target_um} µm did not finish");
        }
        let at = duty[axis];
        let mut k = 0u64;
        self.run_for(hold_s, |t| {
            k += 1;
            if k.is_multiple_of(FIGURE_DECIMATION) {
                trace.push((t.sample.duty[axis], t.sample.position_um[axis]));
            }
        });
        Ok(at)
    }
}
