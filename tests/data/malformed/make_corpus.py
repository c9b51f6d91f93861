"""Writes the malformed-file corpus next to this script (tests/test_bad_files.py runs it).

Each file starts with ``# expect: TEXT``: the one-line error its command must print
(after the file's name). The file's prefix says which command reads it: ``sc_`` `hil run`,
``mech_`` `hil analyze`, ``machine_`` `hil supervisor --machine`, ``sweep_`` `hil campaign`.
Run ``python tests/data/malformed/make_corpus.py`` to write the files again.
"""
from __future__ import annotations

from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent.parent.parent
SCENARIO = (ROOT / "scenarios" / "arm2_baseline.toml").read_text()
MECH = (ROOT / "tests" / "data" / "arm2_teeth.toml").read_text()
MACHINE = (ROOT / "docs" / "examples" / "arm2_machine.toml").read_text()

FAULT = '\n[[faults]]\nat_s = 1.0\ntarget = "{target}"\nkind = "{kind}"\n{extra}\n'


def sc_replace(old: str, new: str):
    assert old in SCENARIO, old
    return SCENARIO.replace(old, new, 1)


def sc_fault(kind: str, extra: str = "", target: str = "m1"):
    return SCENARIO + FAULT.format(target=target, kind=kind, extra=extra)


def sc_add(section: str, line: str):
    return sc_replace(f"[{section}]\n", f"[{section}]\n{line}\n") if f"[{section}]\n" in SCENARIO else SCENARIO + f"\n[{section}]\n{line}\n"


def mech_replace(old: str, new: str):
    assert old in MECH, old
    return MECH.replace(old, new, 1)


def machine_replace(old: str, new: str):
    assert old in MACHINE, old
    return MACHINE.replace(old, new, 1)


DEEP = "x = " + "[" * 5000 + "]" * 5000 + "\n"
SCENARIOS = {
    # structure and encoding
    "non_utf8": (b"name = \"caf\xe9\"\n" + SCENARIO.encode(), "not UTF-8"),
    "deep_arrays": (DEEP + SCENARIO, "nested too deeply"),
    "deep_tables": ("x = " + "{ a = " * 40 + "1" + " }" * 40 + "\n" + SCENARIO, "nested too deeply"),
    "not_toml": (SCENARIO.replace("[timing]", "[timing"), "not valid TOML"),
    "empty": ("", "mechanism"),
    "unknown_top_key": ("colour = 3\n" + SCENARIO, "unknown key(s) ['colour']"),
    "timing_not_table": (SCENARIO.replace("[timing]\nperiod_s = 0.001\nduration_s = 2.5\n", "timing = 5\n"), "[timing] expected a table"),
    # timing
    "duration_1e308": (sc_replace("duration_s = 2.5", "duration_s = 1e308"), "timing.duration_s = 1e+308"),
    "duration_1e9": (sc_replace("duration_s = 2.5", "duration_s = 1e9"), "timing.duration_s = 1000000000.0"),
    "duration_nan": (sc_replace("duration_s = 2.5", "duration_s = nan"), "timing.duration_s = nan"),
    "duration_inf": (sc_replace("duration_s = 2.5", "duration_s = inf"), "timing.duration_s = inf"),
    "duration_negative": (sc_replace("duration_s = 2.5", "duration_s = -1"), "timing.duration_s = -1"),
    "duration_zero": (sc_replace("duration_s = 2.5", "duration_s = 0"), "timing.duration_s = 0"),
    "duration_string": (sc_replace("duration_s = 2.5", 'duration_s = "2.5"'), "timing.duration_s = '2.5'"),
    "duration_bool": (sc_replace("duration_s = 2.5", "duration_s = true"), "timing.duration_s = True"),
    "duration_huge_int": (sc_replace("duration_s = 2.5", "duration_s = 9" + "0" * 400), "timing.duration_s = 9000"),
    "period_1e-12": (sc_replace("period_s = 0.001", "period_s = 1e-12"), "timing.period_s = 1e-12"),
    "period_zero": (sc_replace("period_s = 0.001", "period_s = 0"), "timing.period_s = 0"),
    "period_5": (sc_replace("period_s = 0.001", "period_s = 5"), "timing.period_s = 5"),
    "period_string": (sc_replace("period_s = 0.001", 'period_s = "fast"'), "timing.period_s = 'fast'"),
    "mode_unknown": (sc_add("timing", 'mode = "turbo"'), "timing.mode = 'turbo'"),
    # bus
    "bus_interface_unknown": (sc_add("bus", 'interface = "nosuchbus"'), "bus.interface = 'nosuchbus'"),
    "bus_interface_int": (sc_add("bus", "interface = 7"), "bus.interface = 7"),
    "bus_bitrate_low": (sc_add("bus", "bitrate = 5"), "bus.bitrate = 5"),
    "bus_bitrate_float": (sc_add("bus", "bitrate = 1e6"), "bus.bitrate = 1000000.0"),
    "bus_channel_list": (sc_add("bus", "channel = [1]"), "bus.channel = [1]"),
    "bus_unknown_key": (sc_add("bus", "speed = 3"), "unknown key(s) ['speed']"),
    # control
    "kp_negative": (sc_replace("kp_per_s2 = [400.0, 400.0]", "kp_per_s2 = [-400.0, 400.0]"), "control.kp_per_s2 = [-400.0, 400.0]"),
    "kp_zero": (sc_replace("kp_per_s2 = [400.0, 400.0]", "kp_per_s2 = 0"), "control.kp_per_s2 = 0"),
    "kp_wrong_length": (sc_replace("kp_per_s2 = [400.0, 400.0]", "kp_per_s2 = [400.0]"), "control.kp_per_s2 = [400.0]"),
    "kp_1e308": (sc_replace("kp_per_s2 = [400.0, 400.0]", "kp_per_s2 = [1e308, 400.0]"), "control.kp_per_s2 = [1e+308, 400.0]"),
    "kd_negative": (sc_replace("kd_per_s = [40.0, 40.0]", "kd_per_s = [-40.0, 40.0]"), "control.kd_per_s = [-40.0, 40.0]"),
    "ki_nan": (sc_add("control", "ki_per_s3 = [nan, 1.0]"), "control.ki_per_s3 = [nan, 1.0]"),
    "preload_above_max_torque": (sc_replace("preload_margin_nm = 0.02", "preload_margin_nm = 5.0"), "control.preload_margin_nm = 5.0: expected a torque margin in N m >= 0, below 0.3"),
    "preload_negative": (sc_replace("preload_margin_nm = 0.02", "preload_margin_nm = -1"), "control.preload_margin_nm = -1"),
    "q0_strings": (sc_replace("q0_rad = [0.0, 1.0]", 'q0_rad = ["a", "b"]'), "control.q0_rad = ['a', 'b']"),
    "q0_huge": (sc_replace("q0_rad = [0.0, 1.0]", "q0_rad = [1e308, 1.0]"), "control.q0_rad = [1e+308, 1.0]"),
    "feedforward_string": (sc_add("control", 'feedforward_load = "yes"'), "control.feedforward_load = 'yes'"),
    "feedforward_without_load": (sc_add("control", "feedforward_load = true"), "control.feedforward_load = True"),
    "control_unknown_key": (sc_add("control", "gain = 1"), "unknown key(s) ['gain']"),
    # load
    "load_constant_1e308": (sc_add("load", "constant_nm = 1e308"), "load.constant_nm = 1e+308"),
    "load_constant_length": (sc_add("load", "constant_nm = [1.0, 2.0, 3.0]"), "load.constant_nm = [1.0, 2.0, 3.0]"),
    "load_sine_hz_zero": (sc_add("load", "sine_frequency_hz = 0"), "load.sine_frequency_hz = 0"),
    "load_sine_hz_huge": (sc_add("load", "sine_frequency_hz = 1e9"), "load.sine_frequency_hz = 1000000000.0"),
    "load_start_negative": (sc_add("load", "start_s = -1"), "load.start_s = -1"),
    "load_ramp_huge": (sc_add("load", "ramp_s = 1e9"), "load.ramp_s = 1000000000.0"),
    "load_path_force_not_path": (sc_add("load", "path_force_n = 5"), "load.path_force_n = 5.0"),
    "load_unknown_key": (sc_add("load", "weight = 1"), "unknown key(s) ['weight']"),
    # noise and model errors
    "noise_counts_negative": (sc_add("noise", "motor_counts = -1"), "noise.motor_counts = -1"),
    "noise_seed_float": (sc_add("noise", "seed = 1.5"), "noise.seed = 1.5"),
    "noise_seed_negative": (sc_add("noise", "seed = -1"), "noise.seed = -1"),
    "noise_tpdo_loss_5": (sc_add("noise", "tpdo_loss = 5"), "noise.tpdo_loss = 5"),
    "noise_tpdo_loss_nan": (sc_add("noise", "tpdo_loss = nan"), "noise.tpdo_loss = nan"),
    "model_inertia_zero": (sc_add("model_error", "inertia_scale = 0"), "model_error.inertia_scale = 0"),
    "model_stiffness_huge": (sc_add("model_error", "stiffness_scale = 1e308"), "model_error.stiffness_scale = 1e+308"),
    "model_clearance_string": (sc_add("model_error", 'clearance_scale = "big"'), "model_error.clearance_scale = 'big'"),
    # trajectory
    "traj_kind_unknown": (sc_replace('kind = "sine"', 'kind = "spin"'), "trajectory.kind = 'spin'"),
    "traj_amplitude_length": (sc_replace("amplitude_rad = [0.3, 0.2]", "amplitude_rad = [0.3]"), "trajectory.amplitude_rad = [0.3]"),
    "traj_frequency_negative": (sc_replace("frequency_hz = [0.5, 0.7]", "frequency_hz = [-1.0, 0.7]"), "trajectory.frequency_hz = [-1.0, 0.7]"),
    "traj_frequency_huge": (sc_replace("frequency_hz = [0.5, 0.7]", "frequency_hz = [1e9, 0.7]"), "trajectory.frequency_hz = [1000000000.0, 0.7]"),
    "traj_path_on_arm2": (sc_replace('kind = "sine"\noffset_rad = [0.0, 1.0]\namplitude_rad = [0.3, 0.2]\nfrequency_hz = [0.5, 0.7]', 'kind = "path"\npath = "circle"'), "trajectory.kind = 'path'"),
    "traj_quintic_duration_huge": (sc_replace('kind = "sine"\noffset_rad = [0.0, 1.0]\namplitude_rad = [0.3, 0.2]\nfrequency_hz = [0.5, 0.7]', 'kind = "quintic"\nduration_s = 1e9'), "trajectory.duration_s = 1000000000.0"),
    "traj_piecewise_empty": (sc_replace('kind = "sine"\noffset_rad = [0.0, 1.0]\namplitude_rad = [0.3, 0.2]\nfrequency_hz = [0.5, 0.7]', 'kind = "piecewise"\nsegments = []'), "trajectory.segments"),
    "traj_piecewise_nested": (sc_replace('kind = "sine"\noffset_rad = [0.0, 1.0]\namplitude_rad = [0.3, 0.2]\nfrequency_hz = [0.5, 0.7]', 'kind = "piecewise"\n[[trajectory.segments]]\nkind = "piecewise"'), "trajectory.segments[0].kind = 'piecewise'"),
    "traj_segment_start_negative": (sc_replace('kind = "sine"\noffset_rad = [0.0, 1.0]\namplitude_rad = [0.3, 0.2]\nfrequency_hz = [0.5, 0.7]', 'kind = "piecewise"\n[[trajectory.segments]]\nkind = "hold"\nstart_s = -1'), "trajectory.segments[0].start_s = -1"),
    "traj_unknown_key": (sc_add("trajectory", "speed = 2"), "unknown key(s) ['speed']"),
    # faults
    "fault_after_the_run": (SCENARIO + FAULT.format(target="m1", kind="torque_loss", extra="").replace("at_s = 1.0", "at_s = 100.0"), "faults[0].at_s = 100.0: expected a time in seconds >= 0, within the run"),
    "fault_at_negative": (SCENARIO + FAULT.format(target="m1", kind="torque_loss", extra="").replace("at_s = 1.0", "at_s = -1.0"), "faults[0].at_s = -1.0"),
    "fault_at_missing": (SCENARIO + FAULT.format(target="m1", kind="torque_loss", extra="").replace("at_s = 1.0\n", ""), "faults[0].at_s = None"),
    "fault_target_unknown": (sc_fault("torque_loss", target="m7"), "faults[0].target = 'm7'"),
    "fault_target_missing": (SCENARIO + '\n[[faults]]\nat_s = 1.0\nkind = "torque_loss"\n', "faults[0].target = None"),
    "fault_kind_unknown": (sc_fault("melt"), "faults[0].kind = 'melt'"),
    "fault_kind_missing": (SCENARIO + '\n[[faults]]\nat_s = 1.0\ntarget = "m1"\n', "faults[0].kind = None"),
    "fault_internal_bad_code": (sc_fault("internal", "code = 0x1234"), "faults[0].code = 4660: expected an internal fault code"),
    "fault_internal_code_string": (sc_fault("internal", 'code = "0x2310"'), "faults[0].code = '0x2310'"),
    "fault_tpdo_delay_zero": (sc_fault("tpdo_delay", "delay_syncs = 0"), "faults[0].delay_syncs = 0"),
    "fault_babbling_no_cob_id": (sc_fault("babbling"), "faults[0].cob_id missing"),
    "fault_babbling_cob_id_wide": (sc_fault("babbling", "cob_id = 0x800"), "faults[0].cob_id = 2048"),
    "fault_babbling_flood": (sc_fault("babbling", "cob_id = 0x100\nframes_per_cycle = 1000000000"), "faults[0].frames_per_cycle = 1000000000"),
    "fault_unknown_parameter": (sc_fault("torque_loss", "colour = 1"), "unknown parameter(s) ['colour'] for a 'torque_loss' fault"),
    "fault_tpdo_loss_probability": (sc_fault("tpdo_loss", "probability = 5"), "faults[0].probability = 5"),
    "fault_bus_duration_string": (sc_fault("loss_burst", 'duration_s = "0.5"', target="bus"), "faults[0].duration_s = '0.5'"),
    "fault_bus_probability_5": (sc_fault("random_loss", "probability = 5", target="bus"), "faults[0].probability = 5"),
    "fault_bus_delay_negative": (sc_fault("delay", "delay_cycles = -3", target="bus"), "faults[0].delay_cycles = -3"),
    "fault_bus_delay_float": (sc_fault("delay", "delay_cycles = 1.5", target="bus"), "faults[0].delay_cycles = 1.5"),
    "fault_bus_duration_nan": (sc_fault("loss_burst", "duration_s = nan", target="bus"), "faults[0].duration_s = nan"),
    "fault_bus_actuator_kind": (sc_fault("power_loss", target="bus"), "faults[0].kind = 'power_loss'"),
    "fault_bus_unknown_parameter": (sc_fault("loss_burst", "cob_id = 1", target="bus"), "unknown parameter(s) ['cob_id'] for a 'loss_burst' fault"),
    "faults_not_array": ("faults = 5\n" + SCENARIO, "faults = 5"),
    "faults_not_tables": ("faults = [1, 2]\n" + SCENARIO, "[faults[0]] expected a table"),
    # criteria and drives
    "criteria_mode_unknown": (sc_replace('expected_modes = ["REDUNDANT"]', 'expected_modes = ["FLYING"]'), "criteria.expected_modes = ['FLYING']"),
    "criteria_error_zero": (sc_replace("max_tracking_error_rad = 0.02", "max_tracking_error_rad = 0"), "criteria.max_tracking_error_rad = 0"),
    "criteria_overruns_negative": (sc_add("criteria", "max_overruns = -1"), "criteria.max_overruns = -1"),
    "criteria_stop_unknown": (sc_add("criteria", 'expected_stop = "whatever"'), "criteria.expected_stop = 'whatever'"),
    "criteria_losses_bool": (sc_replace("max_contact_losses_redundant = 0", "max_contact_losses_redundant = true"), "criteria.max_contact_losses_redundant = True"),
    "criteria_unknown_key": (sc_add("criteria", "speed = 1"), "unknown key(s) ['speed']"),
    "drives_profile_unknown": (sc_add("drives", 'profile = "nope"'), "drives.profile = 'nope'"),
    "drives_unknown_line": (sc_add("drives", 'm9 = "ideal"'), "unknown key(s) ['m9']"),
    # names and the mechanism key
    "mechanism_unknown": (sc_replace('mechanism = "arm2"', 'mechanism = "arm9"'), "mechanism = 'arm9'"),
    "mechanism_int": (sc_replace('mechanism = "arm2"', "mechanism = 5"), "mechanism = 5"),
    "mechanism_missing_file": (sc_replace('mechanism = "arm2"', 'mechanism = "no_such_mechanism.toml"'), "not found"),
    "mechanism_file_bad": (sc_replace('mechanism = "arm2"', 'mechanism = "mech_a1_string.toml"'), "body.a1_m = '0.2286'"),
    "mechanism_file_tiny_substep": (sc_replace('mechanism = "arm2"', 'mechanism = "mech_substep_1e-12.toml"'), "substep_s = 1e-12"),
    "name_empty": (sc_replace('name = "arm2_baseline"', 'name = ""'), "name = ''"),
    "description_int": (sc_replace('description = "arm2 tracking', 'description = 5\nx = "arm2 tracking'), "description = 5"),
}

MECHS = {
    "a1_string": (mech_replace("a1_m = 0.2286", 'a1_m = "0.2286"'), "body.a1_m = '0.2286'"),
    "a1_bool": (mech_replace("a1_m = 0.2286", "a1_m = true"), "body.a1_m = True"),
    "a1_negative": (mech_replace("a1_m = 0.2286", "a1_m = -1.0"), "body.a1_m = -1.0"),
    "a1_nan": (mech_replace("a1_m = 0.2286", "a1_m = nan"), "body.a1_m = nan"),
    "body_unknown_key": (mech_replace("a1_m = 0.2286", "a1_m = 0.2286\ncolour = 1"), "unknown key(s) ['colour']"),
    "body_kind_unknown": (mech_replace('kind = "planar2r"', 'kind = "blob"'), "body.kind"),
    "body_missing": (mech_replace('[body]\nkind = "planar2r"', '[bodyx]\nkind = "planar2r"'), "unknown key(s) ['bodyx']"),
    "max_torque_1e308": (mech_replace("clearance_rad = 0.05", "clearance_rad = 0.05\nmax_torque_nm = 1e308"), "line_defaults.max_torque_nm = 1e+308"),
    "encoder_counts_1e12": (mech_replace("clearance_rad = 0.05", "clearance_rad = 0.05\nencoder_counts_per_rev = 1000000000000"), "line_defaults.encoder_counts_per_rev = 1000000000000"),
    "encoder_counts_float": (mech_replace("clearance_rad = 0.05", "clearance_rad = 0.05\nencoder_counts_per_rev = 16384.5"), "line_defaults.encoder_counts_per_rev = 16384.5"),
    "joint_names_int": (mech_replace('joint_names = ["shoulder", "elbow"]', "joint_names = 5"), "joint_names = 5"),
    "joint_names_count": (mech_replace('joint_names = ["shoulder", "elbow"]', 'joint_names = ["shoulder"]'), "joint_names = ['shoulder']: expected 2 joint names"),
    "substep_1e-12": (mech_replace('name = "arm2-from-teeth"', 'name = "arm2-from-teeth"\nsubstep_s = 1e-12'), "substep_s = 1e-12"),
    "substep_string": (mech_replace('name = "arm2-from-teeth"', 'name = "arm2-from-teeth"\nsubstep_s = "fast"'), "substep_s = 'fast'"),
    "clearance_nan": (mech_replace('name = "m1"\n', 'name = "m1"\nclearance_rad = nan\n'), "lines[0].clearance_rad = nan"),
    "stiffness_string": (mech_replace('name = "m1"\n', 'name = "m1"\nstiffness_nm_per_rad = "stiff"\n'), "lines[0].stiffness_nm_per_rad = 'stiff'"),
    "rotor_inertia_zero": (mech_replace('name = "m1"\n', 'name = "m1"\nrotor_inertia_kgm2 = 0\n'), "lines[0].rotor_inertia_kgm2 = 0"),
    "preload_sense_2": (mech_replace('name = "m1"\n', 'name = "m1"\npreload_sense = 2\n'), "lines[0].preload_sense = 2"),
    "line_name_int": (mech_replace('name = "m1"\n', "name = 1\n"), "lines[0].name = 1"),
    "line_unknown_key": (mech_replace('name = "m1"\n', 'name = "m1"\nwidth = 3\n'), "unknown key(s) ['width']"),
    "line_defaults_name": (mech_replace("clearance_rad = 0.05", 'clearance_rad = 0.05\nname = "x"'), "line_defaults.name = 'x'"),
    "stages_string": (mech_replace("stages = [[[96, 15], [96, 15]]]", 'stages = "x"'), "lines[1].stages = 'x'"),
    "stages_zero_tooth": (mech_replace("stages = [[[96, 15], [96, 15]]]", "stages = [[[96, 0]]]"), "non-zero tooth"),
    "first_joint_9": (mech_replace("first_joint = 2", "first_joint = 9"), "lines[2].first_joint = 9"),
    "motor_axis_2": (mech_replace("motor_axis = -1", "motor_axis = 2"), "motor_axis"),
    "no_lines": (MECH.split("[[lines]]")[0], "lines"),
    "non_utf8": (b"# \xff\xfe\n" + MECH.encode(), "not UTF-8"),
    "deep_stages": (mech_replace("stages = [[[96, 15], [96, 15]]]", "stages = " + "[" * 5000 + "]" * 5000), "nested too deeply"),
    "matrix_shape": ("structure_matrix = [[1.0, 2.0]]\n" + MECH, "structure_matrix"),
}

MACHINES = {
    "period_1e-12": (machine_replace("period_s = 0.002 ", "period_s = 1e-12 "), "period_s = 1e-12"),
    "max_torque_1e308": (machine_replace("max_torque_nm = 0.3\npolarity", "max_torque_nm = 1e308\npolarity"), "lines[0].max_torque_nm = 1e+308"),
    "node_id_300": (machine_replace("node_id = 1\n", "node_id = 300\n"), "lines[0].node_id = 300"),
    "encoder_counts_1e12": (machine_replace("encoder_counts_per_rev = 16384 ", "encoder_counts_per_rev = 1000000000000 "), "lines[2].encoder_counts_per_rev = 1000000000000"),
    "home_nan": (machine_replace("home_rad = [0.0, 0.0]", "home_rad = [nan, 0.0]"), "home_rad = [nan, 0.0]"),
    "interface_int": (machine_replace('interface = "socketcan"', "interface = 5"), "bus.interface = 5"),
    "unknown_key": ("colour = 1\n" + MACHINE, "unknown key(s) ['colour']"),
    "non_utf8": (b"# \xff\n" + MACHINE.encode(), "not UTF-8"),
}

SWEEP = '# expect: {expect}\nbase = "../../../scenarios/arm2_torque_loss_m1.toml"\n{body}\n'
SWEEPS = {
    "axis_unknown": ("[sweep]\ncolour = [1, 2]", "unknown axis"),
    "fault_after_the_run": ("[sweep]\nfault_time_s = [100.0]", "at_s = 100.0"),
    "seed_negative": ("[sweep]\nseed = [-1]", "seed = -1"),
    "empty_axis": ("[sweep]\nseed = []", "sweep.seed = []"),
}


def write() -> int:
    for old in HERE.glob("*.toml"):
        old.unlink()
    count = 0
    for prefix, cases in (("sc", SCENARIOS), ("mech", MECHS), ("machine", MACHINES)):
        for name, (text, expect) in cases.items():
            body = text if isinstance(text, bytes) else text.encode()
            (HERE / f"{prefix}_{name}.toml").write_bytes(f"# expect: {expect}\n".encode() + body)
            count += 1
    for name, (body, expect) in SWEEPS.items():
        (HERE / f"sweep_{name}.toml").write_text(SWEEP.format(expect=expect, body=body))
        count += 1
    (HERE / "sweep_base_missing.toml").write_text('# expect: not found\nbase = "nowhere.toml"\n[sweep]\nseed = [1]\n')
    return count + 1


if __name__ == "__main__":
    print(f"wrote {write()} files to {HERE}")
