//! Our URScript servo program (`urscript/surgmoe_servo.script`), rendered with the driver's
//! parameters. It implements the register protocol of [`crate::registers`] on the robot; the
//! emulator executes this text ([`crate::urscript_vm`]), so its tests exercise the program itself.

use crate::rcm::MAX_JOINT_STEP_RAD;

/// The program's text with `{{...}}` placeholders.
pub const TEMPLATE: &str = include_str!("../urscript/surgmoe_servo.script");

/// First line of the program; the emulator recognises our program by it.
pub const PROGRAM_HEADER: &str = "def surgmoe_servo():";

/// Parameters of the servo loop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ServoParameters {
    /// servoj lookahead time, seconds (0.03–0.2).
    pub lookahead_time_s: f64,
    /// servoj proportional gain (100–2000).
    pub gain: f64,
    /// A target further than this from the last one (any joint) is refused and latches a stop,
    /// radians; at most [`MAX_JOINT_STEP_RAD`], the RCM controller's own limit.
    pub max_step_rad: f64,
    /// Cycles without a heartbeat change (or, while servoing, without a new target) before the
    /// program stops the arm.
    pub watchdog_cycles: u32,
}

impl Default for ServoParameters {
    fn default() -> Self {
        ServoParameters {
            lookahead_time_s: 0.1,
            gain: 300.0,
            max_step_rad: MAX_JOINT_STEP_RAD,
            watchdog_cycles: 10,
        }
    }
}

/// Why parameters were refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScriptError {
    #[error("servoj lookahead time {0} s is outside 0.03..=0.2")]
    Lookahead(f64),
    #[error("servoj gain {0} is outside 100..=2000")]
    Gain(f64),
    #[error("the per-cycle joint step {0} rad must be positive and at most {MAX_JOINT_STEP_RAD}")]
    Step(f64),
    #[error("the watchdog must allow 1 to 1000 cycles")]
    Watchdog,
}

/// The program text for these parameters (URScript's documented ranges are enforced here, so
/// the controller never rejects it at run time).
pub fn render(parameters: &ServoParameters) -> Result<String, ScriptError> {
    let ServoParameters {
        lookahead_time_s,
        gain,
        max_step_rad,
        watchdog_cycles,
    } = *parameters;
    if !(0.03..=0.2).contains(&lookahead_time_s) {
        return Err(ScriptError::Lookahead(lookahead_time_s));
    }
    if !(100.0..=2000.0).contains(&gain) {
        return Err(ScriptError::Gain(gain));
    }
    if !(max_step_rad > 0.0 && max_step_rad <= MAX_JOINT_STEP_RAD) {
        return Err(ScriptError::Step(max_step_rad));
    }
    if !(1..=1000).contains(&watchdog_cycles) {
        return Err(ScriptError::Watchdog);
    }
    Ok(TEMPLATE
        .replace("{{MAX_STEP}}", &format!("{max_step_rad:.9}"))
        .replace("{{WATCHDOG_CYCLES}}", &watchdog_cycles.to_string())
        .replace("{{LOOKAHEAD_TIME}}", &format!("{lookahead_time_s:.4}"))
        .replace("{{GAIN}}", &format!("{gain:.1}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registers;

    #[test]
    fn renders_a_program_the_controller_can_load_with_every_placeholder_filled() {
        let program = render(&ServoParameters::default()).unwrap();
        assert!(!program.contains("{{"), "{program}");
        assert!(program.contains("LOOKAHEAD_TIME = 0.1000"));
        assert!(program.contains("WATCHDOG_CYCLES = 10"));
        crate::urscript_vm::Program::load(&program).unwrap();
        assert!(
            crate::urscript_vm::Program::load(TEMPLATE).is_err(),
            "the raw template has placeholders"
        );
    }

    #[test]
    fn the_program_names_the_register_layout_of_the_driver() {
        // Behaviour is tested by executing the program (ursim); this pins the numbers.
        let program = render(&ServoParameters::default()).unwrap();
        for (name, register) in [
            ("HEARTBEAT", registers::HEARTBEAT),
            ("COMMAND", registers::COMMAND),
            ("GRIPPER", registers::GRIPPER),
            ("COUNTER", registers::TARGET_COUNTER),
            ("TARGET", registers::JOINT_TARGET),
        ] {
            assert!(
                program.contains(&format!("  {name} = {register}\n")),
                "{name}"
            );
        }
    }

    #[test]
    fn out_of_range_parameters_are_refused() {
        let base = ServoParameters::default();
        assert_eq!(
            render(&ServoParameters {
                lookahead_time_s: 0.5,
                ..base
            }),
            Err(ScriptError::Lookahead(0.5))
        );
        assert_eq!(
            render(&ServoParameters { gain: 50.0, ..base }),
            Err(ScriptError::Gain(50.0))
        );
        assert!(matches!(
            render(&ServoParameters {
                max_step_rad: f64::NAN,
                ..base
            }),
            Err(ScriptError::Step(_))
        ));
        assert_eq!(
            render(&ServoParameters {
                watchdog_cycles: 0,
                ..base
            }),
            Err(ScriptError::Watchdog)
        );
        assert!(matches!(
            render(&ServoParameters {
                max_step_rad: MAX_JOINT_STEP_RAD * 1.5,
                ..base
            }),
            Err(ScriptError::Step(_))
        ));
    }
}
