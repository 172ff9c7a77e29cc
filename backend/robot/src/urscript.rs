//! Our URScript servo program (`urscript/surgmoe_servo.script`), rendered with the driver's
//! parameters. It implements the register protocol of [`crate::registers`] on the robot.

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
    /// Largest joint change per 2 ms cycle, radians.
    pub max_step_rad: f64,
    /// Cycles without a heartbeat change before the program stops the arm.
    pub watchdog_cycles: u32,
}

impl Default for ServoParameters {
    fn default() -> Self {
        ServoParameters {
            lookahead_time_s: 0.1,
            gain: 300.0,
            max_step_rad: std::f64::consts::PI * 0.002,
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
    #[error("the per-cycle joint step {0} rad must be positive and at most π·0.002")]
    Step(f64),
    #[error("the watchdog must allow at least one cycle")]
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
    if !(max_step_rad > 0.0 && max_step_rad <= std::f64::consts::PI * 0.002 + 1e-12) {
        return Err(ScriptError::Step(max_step_rad));
    }
    if watchdog_cycles == 0 {
        return Err(ScriptError::Watchdog);
    }
    Ok(TEMPLATE
        .replace("{{MAX_STEP}}", &format!("{max_step_rad:.9}"))
        .replace("{{WATCHDOG_CYCLES}}", &watchdog_cycles.to_string())
        .replace("{{LOOKAHEAD_TIME}}", &format!("{lookahead_time_s:.4}"))
        .replace("{{GAIN}}", &format!("{gain:.1}")))
}

/// Checks a received program is ours and complete: our header, every placeholder filled, the
/// RTDE watchdog armed, the register layout of [`crate::registers`], and a closing `end`.
pub fn is_complete_program(text: &str) -> bool {
    let trimmed = text.trim_end();
    trimmed.starts_with(PROGRAM_HEADER)
        && trimmed.ends_with("\nend")
        && !trimmed.contains("{{")
        && trimmed.contains("rtde_set_watchdog(\"input_int_register_24\"")
        && trimmed.contains("HEARTBEAT = 24")
        && trimmed.contains("COMMAND = 25")
        && trimmed.contains("TARGET = 24")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::registers;

    #[test]
    fn renders_a_complete_program_with_every_placeholder_filled() {
        let program = render(&ServoParameters::default()).unwrap();
        assert!(is_complete_program(&program), "{program}");
        assert!(program.contains("LOOKAHEAD_TIME = 0.1000"));
        assert!(program.contains("GAIN = 300.0"));
        assert!(program.contains("servoj(q, 0, 0, 0.002, LOOKAHEAD_TIME, GAIN)"));
        assert!(program.contains("WATCHDOG_CYCLES = 10"));
        assert!(
            !is_complete_program(TEMPLATE),
            "the raw template has placeholders"
        );
        assert!(
            !is_complete_program(&program[..program.len() / 2]),
            "truncated"
        );
        assert!(!is_complete_program("def other():\n  sync()\nend"));
    }

    #[test]
    fn the_program_uses_the_register_layout_of_the_driver() {
        let program = render(&ServoParameters::default()).unwrap();
        assert!(program.contains(&format!("HEARTBEAT = {}", registers::HEARTBEAT)));
        assert!(program.contains(&format!("COMMAND = {}", registers::COMMAND)));
        assert!(program.contains(&format!("GRIPPER = {}", registers::GRIPPER)));
        assert!(program.contains(&format!("TARGET = {}", registers::JOINT_TARGET)));
        assert!(program.contains(&format!(
            "write_output_integer_register({}, beat)",
            registers::HEARTBEAT_ECHO
        )));
        for state in [
            registers::ProgramState::WatchdogStop,
            registers::ProgramState::RejectedTarget,
        ] {
            assert!(program.contains(&format!(
                "write_output_integer_register({}, {})",
                registers::PROGRAM_STATE,
                state as i32
            )));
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
    }
}
