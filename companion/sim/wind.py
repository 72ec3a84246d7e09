"""Wind of the simulated flights: Dryden turbulence (MIL-F-8785C, low altitude), discrete
1-cosine gusts and a mean wind, and the low-passed sensor noise, as time series made before
the flight (they do not depend on the vehicle's state)."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from companion.sim.mission import Weather

F64 = NDArray[np.float64]
FT = 0.3048  # metres per foot (MIL-F-8785C states its turbulence scales in feet)


def dryden_wind(
    rng: np.random.Generator, n: int, rate_hz: float, weather: Weather, span_m: float
) -> dict[str, F64]:
    """Dryden turbulence (MIL-F-8785C, low altitude) as time series, by spectral shaping.

    White noise is shaped in the frequency domain by the square root of each Dryden spectrum
    and scaled to the component's variance, so the series has the Dryden spectrum exactly in
    expectation and costs one FFT per component. Frozen turbulence (Taylor) turns spatial
    into temporal frequencies at the speed ``max(wind, 2 m/s)``: in hover the airspeed is the
    wind's, and the 2 m/s floor keeps the time scale ``L / V`` finite in calm air.

    Args:
        rng: the generator.
        n: samples.
        rate_hz: Hz.
        weather: intensity (W20) and reference altitude.
        span_m: the rotor span that sets the gradient filters' break (m).

    Returns:
        ``u, v, w`` (m/s: along, across the mean wind, up) and ``p, q`` (rad/s: the vertical
        gust's gradients across and along the frame, MIL-F-8785C's p_g and q_g), each (n,).
    """
    zeros = {k: np.zeros(n) for k in ("u", "v", "w", "p", "q")}
    if weather.w20_m_s <= 0 or n < 2:
        return zeros
    h_ft = max(weather.reference_altitude_m / FT, 10.0)
    speed = max(weather.wind_m_s, 2.0)
    sigma_w = 0.1 * weather.w20_m_s
    sigma_uv = sigma_w / (0.177 + 0.000823 * h_ft) ** 0.4
    l_w = h_ft * FT
    l_uv = h_ft / (0.177 + 0.000823 * h_ft) ** 1.2 * FT
    omega: F64 = 2 * np.pi * np.fft.rfftfreq(n, d=1.0 / rate_hz).astype(np.float64)

    def shaped(shape: F64, sigma: float) -> tuple[F64, NDArray[np.complex128]]:
        spectrum = np.fft.rfft(rng.standard_normal(n))
        # Each rfft bin but DC and Nyquist stands for two bins of the full FFT.
        weights = np.full(shape.size, 2.0)
        weights[0] = 1.0
        if n % 2 == 0:
            weights[-1] = 1.0
        gain = np.sqrt(shape)
        scale = sigma / math.sqrt(float(np.sum(weights * shape)) / n)
        filtered = spectrum * gain * scale
        return np.fft.irfft(filtered, n), filtered

    x_uv = l_uv * omega / speed
    x_w = l_w * omega / speed
    u, _ = shaped(1.0 / (1.0 + x_uv**2), sigma_uv)
    v, _ = shaped((1.0 + 3.0 * x_uv**2) / (1.0 + x_uv**2) ** 2, sigma_uv)
    w, w_spec = shaped((1.0 + 3.0 * x_w**2) / (1.0 + x_w**2) ** 2, sigma_w)
    # p_g: its own spectrum, sigma^2 0.8 (pi L / 4 b)^(1/3) / (V L) / (1 + (4 b w / pi V)^2).
    sigma_p = sigma_w * math.sqrt(0.8 / (speed * l_w)) * (math.pi * l_w / (4 * span_m)) ** (1 / 6)
    p, _ = shaped(1.0 / (1.0 + (4 * span_m * omega / (math.pi * speed)) ** 2), sigma_p)
    # q_g = (s / V) / (1 + 4 b s / (pi V)) w_g: the along-wind gradient of the same gust field.
    jw = 1j * omega
    q = np.fft.irfft(w_spec * (jw / speed) / (1.0 + 4 * span_m * jw / (math.pi * speed)), n)
    return {"u": u, "v": v, "w": w, "p": p, "q": q}


def gust_series(t: F64, gusts: tuple[tuple[float, float, float, float, float], ...]) -> F64:
    """Discrete 1-cosine gusts, (n, 3) north, east, up (m/s), summed."""
    out = np.zeros((t.size, 3))
    for start, duration, north, east, up in gusts:
        inside = (t >= start) & (t < start + duration)
        shape = 0.5 * (1.0 - np.cos(2 * np.pi * (t[inside] - start) / duration))
        out[inside] += shape[:, None] * np.array([north, east, up])[None, :]
    return out


def lowpass_noise(
    rng: np.random.Generator, n: int, rate_hz: float, sigma: float, cutoff_hz: float
) -> F64:
    """White noise of rms ``sigma`` through a first-order low-pass at ``cutoff_hz``, by FFT."""
    if sigma <= 0 or n < 2:
        return np.zeros(n)
    f = np.fft.rfftfreq(n, d=1.0 / rate_hz)
    gain = 1.0 / np.sqrt(1.0 + (f / cutoff_hz) ** 2)
    out: F64 = np.fft.irfft(np.fft.rfft(rng.standard_normal(n)) * gain, n) * sigma
    return out


def wind_series(
    rng: np.random.Generator, n: int, rate_hz: float, weather: Weather, span_m: float
) -> tuple[F64, F64, F64, F64, F64]:
    """The wind at the vehicle, NED (m/s), and the vertical gust's gradients (rad/s).

    Mean wind plus Dryden turbulence (:func:`dryden_wind`, its along/across components turned
    into the mean wind's direction) plus the discrete gusts (:func:`gust_series`).

    Returns:
        ``wind_n, wind_e, wind_d, grad_p, grad_q``, each (n,).
    """
    t: F64 = np.arange(n, dtype=np.float64) / rate_hz
    turb = dryden_wind(rng, n, rate_hz, weather, span_m=span_m)
    c, s = math.cos(weather.wind_from_rad), math.sin(weather.wind_from_rad)
    gust = gust_series(t, weather.gusts)
    wind_n = weather.wind_m_s * c + turb["u"] * c - turb["v"] * s + gust[:, 0]
    wind_e = weather.wind_m_s * s + turb["u"] * s + turb["v"] * c + gust[:, 1]
    wind_d = -(turb["w"] + gust[:, 2])
    return wind_n, wind_e, wind_d, turb["p"], turb["q"]


__all__ = ["dryden_wind", "gust_series", "lowpass_noise", "wind_series"]
