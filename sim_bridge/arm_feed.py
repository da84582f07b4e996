"""The simulator's arm-angle feed: one UDP datagram per arm-IMU sample.

On the drone the four BNO055 arm IMUs sit on I2C; in simulation the sim autopilot
(:mod:`sim_bridge.autopilot_px4like`) sends each sample of
:meth:`sim_bridge.sensors.Sensors.arm_angles` to the daemon over UDP instead. The packet is
defined once, in :mod:`snamd.arm_packet` (its format table is there): this sender encodes
with it and the daemon's receiver (:mod:`snamd.udp_arms`) decodes with it.
"""

from __future__ import annotations

from snamd.arm_packet import (
    N_ARMS,
    PACKET_SIZE,
    ArmPacket,
    ArmPacketError,
    decode_arm_packet,
    encode_arm_packet,
)

__all__ = ["N_ARMS", "PACKET_SIZE", "ArmPacket", "ArmPacketError", "decode_arm_packet",
           "encode_arm_packet"]
