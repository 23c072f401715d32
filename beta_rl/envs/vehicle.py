"""The off-road ATV's identified dynamics (thesis §4.3).

A discrete-time linear model identified from a real ATV driven off-road, one step per 0.025 s
sub-step (the full specification, with its sources: the docs page ``docs/concepts/atv.md``):

    x[k+1] = A x[k] + B u[k],    y[k] = C x[k] + D u[k]

with hidden state x ∈ R⁴, input u = (forward-speed command in cm/s, yaw-rate command in deg/s)
and output y = (slide velocity in cm/s, forward velocity in cm/s, yaw rate in deg/s). Steady-state
gains: 0.863 on the forward channel, −0.943 on the yaw channel.

Frame convention of this project: the model's yaw output is positive *clockwise* (a positive
yaw-rate command gives a negative steady-state yaw rate), so the simulator reads the map-frame yaw
rate as ω = −y₃. A positive steering angle therefore turns the vehicle counter-clockwise, to its
left, in the map frame (x east, y north, heading θ measured from +x).

Steering becomes a yaw-rate command by bicycle kinematics, v·tan(δ)/wheelbase, with v the
vehicle's *measured* forward velocity at each sub-step (the model's output), as in the published
simulator: the forward channel does not depend on the yaw input, so the yaw-rate commands of a
period follow from the hidden state and the speed command, and a vehicle at rest does not turn.

A command is held for a whole control period of K sub-steps, so the K outputs of a period are a
linear function of the hidden state at its start, of the speed command and of the steering's
tan δ / wheelbase: :meth:`VehicleModel.drive` computes them with a few matrix products for a whole
batch, with no loop over sub-steps (:meth:`VehicleModel.rollout` holds a fixed input u instead).
"""

from __future__ import annotations

import math

import torch

__all__ = ["VehicleModel", "A", "B", "C", "D"]

A = [
    [0.9933, 0.0, 0.0, 0.0],
    [0.0, 0.9519, 0.0, 0.0],
    [0.0, 0.0, 1.902, -0.9069],
    [0.0, 0.0, 1.0, 0.0],
]
B = [[0.0, 1.0], [1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]
C = [
    [0.01740, 0.0, 0.0, 0.0],
    [0.0, 0.04152, 0.0, 0.0],
    [0.0, 0.0, -0.002347, -0.002272],
]
D = [[0.0, -2.594], [0.0, 0.0], [0.0, 0.0]]

_CM = 100.0  # cm per m
_DEG = 180.0 / math.pi  # deg per rad


class VehicleModel:
    """The identified model for a batch of vehicles, in SI units at its interface.

    Args:
        substeps: sub-steps per control period (8: 0.2 s at 0.025 s).
        drift: keep the slide channel (x₀, C's first row, D's slide entry). The published simulator
            switched it off (slide velocity 0), which is the default here too.
        wheelbase: the bicycle model's wheelbase in m (2.0), turning a steering angle δ at the
            measured forward speed v into the yaw-rate command v·tan(δ)/wheelbase.
        device: where the matrices live.
    """

    def __init__(
        self,
        substeps: int = 8,
        drift: bool = False,
        wheelbase: float = 2.0,
        device: str | torch.device = "cpu",
    ) -> None:
        if substeps < 1 or wheelbase <= 0:
            raise ValueError(f"substeps={substeps}, wheelbase={wheelbase}: need >= 1 and > 0")
        a, b, c, d = (torch.tensor(m, dtype=torch.float64) for m in (A, B, C, D))
        if not drift:
            a[0, 0], c[0, 0], d[0, 1] = 0.0, 0.0, 0.0
        self.substeps = substeps
        self.wheelbase = wheelbase
        self.a, self.b, self.c, self.d = a, b, c, d
        # y_k = C A^k x0 + (C S_k + D) u for k = 0..K, S_k = Σ_{j<k} A^j B; x_K = A^K x0 + S_K u.
        powers, sums = [torch.eye(4, dtype=torch.float64)], [torch.zeros(4, 2, dtype=torch.float64)]
        for _ in range(substeps):
            sums.append(a @ sums[-1] + b)
            powers.append(a @ powers[-1])
        out_x = torch.stack([c @ p for p in powers])  # [K+1, 3, 4]
        out_u = torch.stack([c @ s + d for s in sums])  # [K+1, 3, 2]
        # A yaw-rate command that changes per sub-step, u₁[j] for j = 0..K: its effect on y_k is
        # C A^(k−1−j) B₁ for j < k and D₁ for j = k; on x_K, A^(K−1−j) B₁ for j < K.
        k1 = substeps + 1
        seq_y = torch.zeros(k1, k1, 3, dtype=torch.float64)
        seq_x = torch.zeros(k1, 4, dtype=torch.float64)
        for j in range(k1):
            seq_y[j, j] = d[:, 1]
            for k in range(j + 1, k1):
                seq_y[j, k] = c @ powers[k - 1 - j] @ b[:, 1]
            if j < substeps:
                seq_x[j] = powers[substeps - 1 - j] @ b[:, 1]
        if seq_y[:, :, 1].abs().max() > 0:  # the closed form of drive() needs this
            raise ValueError("the forward velocity must not depend on the yaw-rate input")
        f32 = dict(dtype=torch.float32, device=device)
        # Row-vector form for a batch: Y = x0 @ Wx + u @ Wu, Y of shape [N, (K+1)·3].
        self._wx = out_x.permute(2, 0, 1).reshape(4, -1).to(**f32)
        self._wu = out_u.permute(2, 0, 1).reshape(2, -1).to(**f32)
        self._ak = powers[-1].T.to(**f32)
        self._sk = sums[-1].T.to(**f32)
        # drive(), on z = (x0, u₀, u₁[0..K]): the measured forward velocity (cm/s) at sub-steps
        # 0..K is z[:5] @ Wf; (Y, x_K) = z @ W, the columns of Y first, then x_K's.
        self._fwd = torch.cat([out_x[:, 1, :].T, out_u[:, 1, 0].unsqueeze(0)]).to(**f32)
        w_y = torch.cat([out_x.permute(2, 0, 1).reshape(4, -1), out_u[:, :, 0].reshape(1, -1)])
        w_x = torch.cat([powers[-1].T, sums[-1][:, 0].unsqueeze(0)])
        self._w = torch.cat(
            [torch.cat([w_y, w_x], 1), torch.cat([seq_y.reshape(k1, -1), seq_x], 1)]
        ).to(**f32)  # [5 + K + 1, (K+1)·3 + 4]
        self._scale = torch.tensor([1.0 / _CM, 1.0 / _CM, -1.0 / _DEG], **f32)
        self.drift = drift
        self._c_pinv = torch.linalg.pinv(c).T.to(**f32)  # [3, 4]

    def steady_state_gain(self) -> torch.Tensor:
        """C (I − A)⁻¹ B + D, shape [3, 2], in the model's units (cm/s, deg/s)."""
        return (
            self.c @ torch.linalg.solve(torch.eye(4, dtype=torch.float64) - self.a, self.b) + self.d
        )

    def drive(
        self, hidden: torch.Tensor, steer: torch.Tensor, speed: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Hold a steering angle ``steer`` [N] (rad) and a speed command ``speed`` [N] (m/s) for
        one control period from hidden states [N, 4].

        At each sub-step k the yaw-rate command is v_k·tan(δ)/wheelbase, v_k the forward velocity
        the model outputs at k (measured, not commanded: the published simulator's bicycle
        kinematics), so a vehicle at rest gets no yaw-rate command. The forward output depends
        only on x0 and the speed command, so the whole sequence is linear in (x0, u₀, tan δ · v).

        Returns:
            ``(velocity, hidden')`` as :meth:`rollout`.
        """
        z = torch.cat([hidden, (speed * _CM).unsqueeze(-1)], -1)  # [N, 5]: x0, u₀ in cm/s
        forward = z @ self._fwd  # [N, K+1] cm/s, measured
        # cm/s → m/s, times tan δ / wheelbase (1/m) → rad/s → deg/s.
        yaw_cmd = forward * (torch.tan(steer) * (_DEG / _CM / self.wheelbase)).unsqueeze(-1)
        out = torch.cat([z, yaw_cmd], -1) @ self._w
        y = out[:, :-4].view(-1, self.substeps + 1, 3)
        return y * self._scale, out[:, -4:]

    def hidden_from_velocity(self, velocity: torch.Tensor) -> torch.Tensor:
        """The hidden state that outputs ``velocity`` (slide, forward in m/s; yaw rate in rad/s,
        map frame) at rest input, by the pseudo-inverse of C (as the published simulator reset)."""
        y = torch.stack(
            [velocity[..., 0] * _CM, velocity[..., 1] * _CM, -velocity[..., 2] * _DEG], -1
        )
        return y @ self._c_pinv

    def rollout(self, hidden: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Hold the model input ``u`` [N, 2] (cm/s, deg/s) for one control period from hidden
        states [N, 4].

        Returns:
            ``(velocity, hidden')``: velocity [N, K + 1, 3] in SI units and the map frame
            (slide m/s, forward m/s, yaw rate rad/s counter-clockwise) at sub-steps 0..K (index k
            is the velocity during sub-step k; index K the one the next period starts from), and
            the hidden state after the period.
        """
        y = (hidden @ self._wx + u @ self._wu).view(-1, self.substeps + 1, 3)
        return y * self._scale, hidden @ self._ak + u @ self._sk

    def to(self, device: str | torch.device) -> VehicleModel:
        for name in ("_wx", "_wu", "_ak", "_sk", "_fwd", "_w", "_scale", "_c_pinv"):
            setattr(self, name, getattr(self, name).to(device))
        return self
