//! The simulated servo drive and force sensor as a bus endpoint: the
//! [`World`] of the simulator behind the frame layouts of the wire layer.
//! Each measurement goes out as frames (force first, the encoder last, so
//! that a daemon triggered by the encoder has both); each torque command
//! received advances the plant one control period, as in `tbac sim`.

use super::{Scenario, World, WorldError};
use crate::bus::{Bus, BusError, Event};
use crate::wire::{EncoderSample, ForceSample, Frame, Layouts, TorqueCommand, WireError};
use std::time::Duration;

/// The servo and sensor.
#[derive(Clone, Debug)]
pub struct Servo {
    world: World,
    layouts: Layouts,
    counter: u64,
}

/// Why serving stopped.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// The bus failed.
    #[error("bus: {0}")]
    Bus(#[from] BusError),
    /// A measurement could not be encoded.
    #[error("encoding: {0}")]
    Wire(#[from] WireError),
    /// No torque command came in time.
    #[error("no torque command for {0:?} after measurement {1}")]
    Silent(Duration, u64),
}

impl Servo {
    /// The servo on `scenario` at period `period_s` [s], speaking `layouts`.
    pub fn new(scenario: &Scenario, period_s: f64, layouts: Layouts) -> Result<Servo, WorldError> {
        Ok(Servo {
            world: World::new(scenario, period_s)?,
            layouts,
            counter: 0,
        })
    }

    /// The world (time, truth).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The current measurement as frames: force A, force B (split samples),
    /// encoder.
    pub fn measurement(&mut self) -> Result<[Option<Frame>; 3], WireError> {
        let m = self.world.measure();
        self.counter = self.counter.wrapping_add(1);
        let (fa, fb) = self.layouts.force.encode(&ForceSample {
            force_nm: m.f,
            status: 0,
            counter: Some(self.counter),
        })?;
        let enc = self.layouts.encoder.encode(&EncoderSample {
            position_rad: m.q_s,
            velocity_rad_s: Some(0.0),
            status: 0,
            counter: Some(self.counter),
        })?;
        Ok([Some(fa), fb, Some(enc)])
    }

    /// Applies a torque-command frame (zero torque unless enabled) and
    /// advances one period; `None` if the frame is not a torque command.
    pub fn apply(&mut self, frame: &Frame) -> Option<Result<TorqueCommand, WireError>> {
        if frame.id != self.layouts.torque.msg.id {
            return None;
        }
        let c = self.layouts.torque.decode(frame);
        if let Ok(cmd) = &c {
            self.world
                .advance(if cmd.enable { cmd.torque_nm } else { 0.0 });
        }
        Some(c)
    }

    /// Lock-step: sends each measurement and waits (at most `timeout`) for
    /// the torque command that advances the plant, for the scenario's
    /// whole duration; `each` sees every command and the world after it.
    /// Returns the commands applied.
    pub fn serve_lockstep(
        &mut self,
        bus: &mut impl Bus,
        timeout: Duration,
        mut each: impl FnMut(&TorqueCommand, &World),
    ) -> Result<u64, ServeError> {
        let steps = self.world.steps();
        let mut applied = 0;
        while applied < steps {
            for f in self.measurement()?.into_iter().flatten() {
                bus.send(&f)?;
            }
            loop {
                match bus.recv(timeout)? {
                    // A refused or foreign frame: the drive ignores it.
                    Some(Event::Frame(f)) => {
                        if let Some(Ok(cmd)) = self.apply(&f) {
                            each(&cmd, &self.world);
                            break;
                        }
                    }
                    Some(Event::Fault(_)) => {}
                    None => return Err(ServeError::Silent(timeout, applied)),
                }
            }
            applied += 1;
        }
        Ok(applied)
    }
}
