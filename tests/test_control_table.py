"""The control table: no overlaps, TurtleBot3 addresses intact, and the doc matches the code."""

from pathlib import Path

from drivers.opencr import control_table as ct

DOC = Path(__file__).resolve().parents[1] / "docs" / "opencr_control_table.md"


def test_items_do_not_overlap_and_fit_the_table() -> None:
    end = 0
    for it in ct.ITEMS:
        assert it.address >= end, it
        end = it.address + it.size
    assert end <= ct.TABLE_SIZE
    assert ct.MWOR_BLOCK_ADDRESS + ct.MWOR_BLOCK_LENGTH == ct.TABLE_SIZE


def test_turtlebot3_addresses_are_kept() -> None:
    expected = {"model_number": (0, 2), "model_information": (2, 4), "firmware_version": (6, 1),
                "id": (7, 1), "millis": (10, 4), "device_status": (18, 1), "heartbeat": (19, 1),
                "battery_voltage": (42, 4), "battery_percentage": (46, 4), "sound": (50, 1),
                "imu_re_calibration": (59, 1), "imu_angular_velocity_x": (60, 4),
                "imu_linear_acceleration_x": (72, 4), "imu_magnetic_x": (84, 4), "imu_orientation_w": (96, 4),
                "imu_orientation_z": (108, 4), "present_current_left": (120, 4), "present_velocity_left": (128, 4),
                "present_position_right": (140, 4), "motor_torque_enable": (149, 1),
                "cmd_velocity_linear_x": (150, 4), "cmd_velocity_linear_y": (154, 4),
                "cmd_velocity_angular_z": (170, 4), "profile_acceleration_left": (174, 4),
                "profile_acceleration_right": (178, 4)}
    for name, (address, size) in expected.items():
        assert (ct.item(name).address, ct.item(name).size) == (address, size), name
    # The TurtleBot3 host's block ends at 181; the MWOR extension starts above it.
    assert ct.TB3_BLOCK_ADDRESS + ct.TB3_BLOCK_LENGTH == 182
    assert min(it.address for it in ct.ITEMS if it.name.startswith(ct.WHEELS)) > 181


def test_encode_decode_round_trip() -> None:
    for it in ct.ITEMS:
        value = 1.5 if it.kind == "f32" else 7
        assert it.decode(it.encode(value)) == value


def test_doc_is_the_generated_table() -> None:
    assert DOC.read_text() == ct.markdown_table(), "run: python -m drivers.opencr > " + str(DOC)
