"""What the daemon did: the counters of its summary JSON and its last log line."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field

__all__ = ["CompanionStats"]


@dataclass
class CompanionStats:
    """What the daemon did; written under ``stats`` in the summary JSON."""

    datagrams: int = 0
    frames_in: int = 0
    frames_out: int = 0
    bad_frames: int = 0  # bad CRC, length, prefix or a frame cut off
    unknown_frames: int = 0  # ids not in common.xml
    signed_ok: int = 0  # signing on: frames whose signature held
    bad_signature: int = 0  # signing on: refused, a wrong signature or a replayed timestamp
    unsigned_refused: int = 0  # signing on: refused, unsigned
    spoofed: int = 0  # sample messages from anyone but the configured autopilot
    handler_errors: int = 0
    sample_messages: dict[str, int] = field(default_factory=dict)  # accepted, by type
    imu_messages: int = 0  # SCALED_IMU, SCALED_IMU2, SCALED_IMU3 from the autopilot (the IMU vote's)
    imu_groups: int = 0  # of them, samples of every IMU at one time given to the IMU vote
    imu_incomplete: int = 0  # times some IMU's message never came for (dropped)
    imu_relearns: int = 0  # an IMU fell silent (a second without a whole group): the IMUs learnt again, the vote restarted
    imu_failovers: list[dict] = field(default_factory=list)  # imu_failover: each IMU asked to stop, {imu, parameter, t_s (the detection's, vehicle time), tries, outcome, answered_value}
    samples: int = 0  # assembled ImuSamples
    invalid_samples: int = 0  # refused by the diagnoser (non-finite, time not increasing)
    unjoined: dict[str, int] = field(default_factory=dict)  # samples made without a recent value of this stream
    late_samples: int = 0  # attitudes not newer than the last sample (dropped)
    off_timeline_samples: int = 0  # a time more than 1 s from the stream's, not (yet) confirmed by the next ones (dropped)
    restarts: int = 0  # the autopilot's clock went back, confirmed: the diagnosis restarted
    time_jumps: int = 0  # the stream resumed more than 1 s ahead, confirmed: the diagnosis restarted
    mode: str = "off"  # how the stream was diagnosed at the end: nominal, model-free, off
    kernels: str | None = None  # how the core's kernels ran: aot (built ahead of time), aot-checked, jit (numba's)
    models_load_ms: float | None = None  # forests loaded when the stream first carried the applied control, after this long (None: at the start, or never)
    models_load_cpu_s: float = 0.0  # the CPU time of that load (its worker thread's own), within stream_cpu_s when it ran while samples flowed
    decisions_without_models: int = 0  # decision points passed while the forests were still loading (none taken)
    rate_hz: float | None = None  # the stream's rate, from its time stamps
    refused: dict[str, int] = field(default_factory=dict)  # samples the diagnoser refused, by reason
    numerical_failures: int = 0
    restored: int = 0  # corrections taken back from state_file at the start
    state_errors: int = 0  # state_file unreadable, or not writable
    gaps: int = 0  # holes in the sample stream the diagnosis stepped over (no decision until they left its window)
    samples_missing: int = 0  # samples missing in them (lost on the link or by the kernel)
    hole_steps: int = 0  # model-free: steps right after a hole in the stream, no evidence of a fault (counted, not reported)
    corrections_sent: int = 0  # ODOMETRY with a pitch to fly on (quality 1..100)
    corrections_unconfident: int = 0  # of them, sent below quality 100 (a fault compensated, not yet sure)
    corrections_failed: int = 0  # ODOMETRY quality -1: no pitch the companion stands behind
    corrections_implausible: int = 0  # of them, a corrected pitch beyond correction_max_offset_deg
    decisions: int = 0  # classifier decisions run
    decisions_expected: int = 0  # decision points of the schedule over the valid samples
    detections: int = 0
    unreported: dict[str, int] = field(default_factory=dict)  # changes confirmed but below min_report, by kind: logged at INFO, neither reported nor compensated
    statustexts: int = 0
    named_values: int = 0
    fault_repeats: int = 0  # STATUSTEXT repeats of the standing fault (fault_repeat_s)
    heartbeats: int = 0
    stream_requests: int = 0
    commands_sent: int = 0
    command_acks: dict[str, int] = field(default_factory=dict)  # "COMMAND:RESULT" -> count
    max_latency_ms: float = 0.0  # datagram received -> correction queued, per sample
    mean_latency_ms: float = 0.0
    samples_over_1ms: int = 0
    link_dropped_in: int = 0
    kernel_drops: int | None = None  # UDP datagrams the kernel dropped (receive buffer full) since the start; None: unknown
    receive_buffer_bytes: int | None = None  # the UDP socket's receive buffer as the kernel sized it
    frames_lost: int = 0  # the autopilot's frames missing from its MAVLink sequence numbers
    wall_time_s: float = 0.0
    cpu_time_s: float = 0.0
    stream_wall_s: float = 0.0  # from the first sample to the last (sampled every 64 samples)
    stream_cpu_s: float = 0.0  # the process's CPU time over stream_wall_s: the cost of serving
    rss_mb: float | None = None  # resident memory at the end of the service (None: unknown)
    rss_anon_mb: float | None = None  # its private part (the rest: shared libraries' pages)
    peak_rss_mb: float | None = None  # the highest resident memory of the process

    @property
    def stream_cpu_pct(self) -> float:
        """CPU share of one core while samples flowed (NaN before two checkpoints)."""
        return 100 * self.stream_cpu_s / self.stream_wall_s if self.stream_wall_s > 0 else math.nan

    def to_json(self) -> dict:
        return asdict(self)

    def summary_line(self) -> str:
        cpu = self.stream_cpu_pct
        return (
            f"companion: {self.samples} samples in {self.wall_time_s:.3f} s, corrections {self.corrections_sent} "
            f"(failed {self.corrections_failed}), decisions {self.decisions}/{self.decisions_expected} expected, "
            f"detections {self.detections}, spoofed {self.spoofed}, invalid {self.invalid_samples}, bad frames {self.bad_frames}, "
            f"missing {self.samples_missing} in {self.gaps} gaps, off the time line {self.off_timeline_samples}, late {self.late_samples}, "
            f"kernel drops {self.kernel_drops if self.kernel_drops is not None else 'n/a'}, frames lost {self.frames_lost}, "
            f"latency max {self.max_latency_ms:.3f} ms mean {self.mean_latency_ms:.3f} ms, cpu {cpu:.0f} % while samples flowed"
        )
