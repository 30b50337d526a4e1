"""Compiled kernels for the simulator's per-link and per-vehicle work (numba, when installed:
``pip install -e ".[fast]"``).

Three loops replace the numpy passes that dominate a tick of a large fleet:

- ``fates``: loss (Bernoulli, Gilbert-Elliott), down windows and jitter for every link, from
  the fault model's uniforms (``LinkFaultModel.next_uniforms``);
- ``exchange``: delays, held copies, freshness, delay compensation and each receiver's
  disagreement sum, one pass over the links in receiver order (``exchange_direct``: the same
  with the fates folded in, for links without delay);
- ``law_step``: eq. 18 with the bounds of eq. 5-6, the saturation direction and the
  anti-wind-up.

The exchange kernels repeat their few lines of loss, copy and sum logic rather than share
helpers: a compiled call per link that takes arrays costs reference counting on each of them,
measured 4x the whole loop (755 against 178 us a tick at N = 10,000). tests/test_kernels.py
holds every one of them to the numpy path, so a change to one that is not made in the others
fails there.

The numpy code stays the reference: ``LinkFaultModel.sample``, the simulator's numpy exchange
and ``coordination.law.step``. Each kernel does the same floating-point operations in the
same order (no fast-math, no fused multiply-add), so ``kernel="numba"`` and ``kernel="numpy"``
give the same run to the bit; tests/test_kernels.py holds them to it.
"""

from __future__ import annotations

import math

import numpy as np

import numba  # the simulator imports this module only when numba is installed (kernels_available)


def _compiled(fn):
    # cache=True: compiled once per machine into __pycache__, not at every start
    return numba.njit(cache=True, nogil=True, fastmath=False, error_model="numpy")(fn)


@_compiled
def _clip(x, lo, hi):
    # np.clip's result for every x, NaN included (it passes through)
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


@_compiled
def _sign(x):
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return x  # 0.0, -0.0 or NaN, as np.sign


@_compiled
def fates(u, flip, jit, has_loss, has_flip, has_jit, bern, ge, p, g2b, b2g, loss_good, loss_bad, bad, delay_mean,
          jitter, cut, has_cut, delivered_out, delay_out):
    """``LinkFaultModel.sample`` from its uniforms: fills ``delivered_out`` and ``delay_out``, and
    steps the Gilbert-Elliott state ``bad`` in place."""
    for e in range(delivered_out.shape[0]):
        lost = False
        if has_loss:
            ue = np.float64(u[e])
            lost = bern[e] and ue < p[e]
            if has_flip:
                f = np.float64(flip[e])
                bad[e] = ge[e] and ((f >= b2g[e]) if bad[e] else (f < g2b[e]))
                if ge[e] and ue < (loss_bad[e] if bad[e] else loss_good[e]):
                    lost = True
        ok = not lost
        if has_cut and cut[e]:
            ok = False
        delivered_out[e] = ok
        if has_jit:
            d = delay_mean[e] + jitter[e] * (2.0 * jit[e] - 1.0)
            delay_out[e] = d if not d < 0.0 else 0.0
        else:
            delay_out[e] = delay_mean[e]


@_compiled
def exchange(k, t, dt, row_start, src, gamma, gamma_dot, degree, ideal_v, delivered, delay, has_delay,
             compensate, fresh_ticks, hist_gamma, hist_gdot, pending, last_stamp, last_gamma, last_gdot,
             link_delivered, link_stale, up_out, dis_out):
    """One tick of the network for every receiver: messages in flight land, newer copies replace
    held ones, stale copies leave the sum; ``dis_out[i] = sum over fresh links (gamma_i - held
    gamma_j)``. Runs without faults (``ideal_v``) take the exact sum of their neighbours."""
    n_hist = hist_gamma.shape[0]
    n_pend = pending.shape[0]
    if has_delay:
        slot = k % n_hist
        for i in range(gamma.shape[0]):
            hist_gamma[slot, i] = gamma[i]
            hist_gdot[slot, i] = gamma_dot[i]
    prow = k % n_pend
    kt = np.float64(k)
    for i in range(gamma.shape[0]):
        gi = gamma[i]
        total = 0.0
        exact = 0.0
        for e in range(row_start[i], row_start[i + 1]):
            j = src[e]
            arrive = delivered[e]
            if arrive:
                link_delivered[e] += 1
            if has_delay:
                d_ticks = np.int64(math.ceil(delay[e] / dt - 1e-9))
                if arrive and d_ticks > 0:
                    at = (k + d_ticks) % n_pend
                    if pending[at, e] < k:
                        pending[at, e] = k
                arrive = arrive and d_ticks == 0
                stamp = pending[prow, e]
                if stamp >= 0 and stamp > last_stamp[e]:
                    hs = stamp % n_hist
                    g_sent = hist_gamma[hs, j]
                    gd_sent = hist_gdot[hs, j]
                    last_gamma[e] = g_sent - gd_sent * (np.float64(stamp) * dt) if compensate[e] else g_sent
                    last_gdot[e] = gd_sent
                    last_stamp[e] = stamp
                pending[prow, e] = -1
            if arrive:
                rate = gamma_dot[j]
                if compensate[e]:
                    last_gdot[e] = rate
                    last_gamma[e] = gamma[j] - rate * t
                else:
                    last_gamma[e] = gamma[j]
                last_stamp[e] = k
            up = np.float64(last_stamp[e]) >= kt - fresh_ticks[e]
            if not up:
                link_stale[e] += 1
            value = last_gamma[e] + last_gdot[e] * t if compensate[e] else last_gamma[e]
            c = gi - value
            c = c * (1.0 if up else 0.0)
            total += c * 1.0
            exact += 1.0 * gamma[j]
            up_out[e] = up or ideal_v[i]
        dis_out[i] = degree[i] * gi - exact if ideal_v[i] else total


@_compiled
def exchange_direct(k, t, row_start, src, gamma, gamma_dot, degree, ideal_v, compensate_v, fresh_v, u, has_loss,
                    flip, has_flip, bern, ge, p, g2b, b2g, loss_good, loss_bad, bad, cut, has_cut, last_stamp,
                    last_gamma, last_gdot, per_link, link_delivered, link_stale, run_v, run_delivered, run_stale,
                    want_up, up_out, dis_out):
    """``fates`` and ``exchange`` in one pass for links without delay: nothing but the held copies
    goes through memory (the fates, the contributions and, unless asked for, the per-link counts
    and fresh flags stay in registers). Per receiver: ``compensate_v``, ``fresh_v``."""
    kt = np.float64(k)
    for i in range(gamma.shape[0]):
        gi = gamma[i]
        r = run_v[i]
        if ideal_v[i]:
            exact = 0.0
            for e in range(row_start[i], row_start[i + 1]):
                exact += 1.0 * gamma[src[e]]
                if want_up:
                    up_out[e] = True
            dis_out[i] = degree[i] * gi - exact
            continue
        comp = compensate_v[i]
        limit = kt - fresh_v[i]
        total = 0.0
        delivered = 0
        stale = 0
        for e in range(row_start[i], row_start[i + 1]):
            j = src[e]
            lost = False
            if has_loss:
                ue = np.float64(u[e])
                lost = bern[e] and ue < p[e]
                if has_flip:
                    f = np.float64(flip[e])
                    bad[e] = ge[e] and ((f >= b2g[e]) if bad[e] else (f < g2b[e]))
                    if ge[e] and ue < (loss_bad[e] if bad[e] else loss_good[e]):
                        lost = True
            arrive = not lost and not (has_cut and cut[e])
            if arrive:
                delivered += 1
                rate = gamma_dot[j]
                if comp:
                    last_gdot[e] = rate
                    last_gamma[e] = gamma[j] - rate * t
                else:
                    last_gamma[e] = gamma[j]
                last_stamp[e] = k
            up = np.float64(last_stamp[e]) >= limit
            if not up:
                stale += 1
            value = last_gamma[e] + last_gdot[e] * t if comp else last_gamma[e]
            c = gi - value
            c = c * (1.0 if up else 0.0)
            total += c * 1.0
            if per_link:
                link_delivered[e] += arrive
                link_stale[e] += not up
            if want_up:
                up_out[e] = up
        run_delivered[r] += delivered
        run_stale[r] += stale
        dis_out[i] = total


@_compiled
def exchange_bernoulli(k, t, row_start, src, gamma, gamma_dot, compensate_v, fresh_v, u, p, cut, last_stamp,
                       last_gamma, last_gdot, run_v, run_delivered, run_stale, dis_out):
    """``exchange_direct`` for the common large-fleet case, with its options fixed so the loop
    keeps to the work: Bernoulli loss only (``u < p``; a link that never loses has p = 0), down
    windows as a mask, totals per run only, no fresh flags."""
    kt = np.float64(k)
    for i in range(gamma.shape[0]):
        gi = gamma[i]
        comp = compensate_v[i]
        limit = kt - fresh_v[i]
        total = 0.0
        delivered = 0
        stale = 0
        for e in range(row_start[i], row_start[i + 1]):
            j = src[e]
            if not (np.float64(u[e]) < p[e] or cut[e]):
                delivered += 1
                rate = gamma_dot[j]
                if comp:
                    last_gdot[e] = rate
                    last_gamma[e] = gamma[j] - rate * t
                else:
                    last_gamma[e] = gamma[j]
                last_stamp[e] = k
            up = np.float64(last_stamp[e]) >= limit
            stale += not up
            value = last_gamma[e] + last_gdot[e] * t if comp else last_gamma[e]
            c = gi - value
            c = c * (1.0 if up else 0.0)
            total += c * 1.0
        run_delivered[run_v[i]] += delivered
        run_stale[run_v[i]] += stale
        dis_out[i] = total


@_compiled
def exchange_ideal(row_start, src, gamma, degree, dis_out):
    """Every link up, every copy current: ``dis_out[i] = deg_i gamma_i - sum_j gamma_j``."""
    for i in range(gamma.shape[0]):
        exact = 0.0
        for e in range(row_start[i], row_start[i + 1]):
            exact += 1.0 * gamma[src[e]]
        dis_out[i] = degree[i] * gamma[i] - exact


@_compiled
def law_step(gamma, gamma_dot, chi_i, is_leader, disagreement, pace, a, b, k, gamma_dot_max, gamma_ddot_max, dt,
             anti_windup, tol, gamma_out, gamma_dot_out, chi_out, gamma_ddot_out, saturated_out, violation_out):
    """``coordination.law.step`` for every vehicle, and whether a bound is exceeded beyond ``tol``
    (``violation_out``). Branch-free (selects only, no scatter), so the loop vectorises."""
    for i in range(gamma.shape[0]):
        gd = gamma_dot[i]
        ref = pace[i] if is_leader[i] else chi_i[i]
        u_cmd = ref - gd
        u_cmd = u_cmd * b[i]
        u_cmd = u_cmd - a[i] * disagreement[i]
        u = _clip(u_cmd, -gamma_ddot_max[i], gamma_ddot_max[i])
        low = 1.0 - gamma_dot_max[i]
        high = 1.0 + gamma_dot_max[i]
        gd_raw = u * dt
        gd_raw = gd_raw + gd
        gd_new = _clip(gd_raw, low, high)
        u_eff = (gd_new - gd) / dt
        gamma_out[i] = gamma[i] + (0.5 * dt) * (gd + gd_new)
        sat_dir = _sign(_sign(u_cmd - u) + _sign(gd_raw - gd_new))
        sat = sat_dir != 0.0
        chi_rate = disagreement[i] * (-k[i])
        chi_new = chi_rate * dt
        chi_new = chi_new + chi_i[i]
        frozen = anti_windup and sat and _sign(chi_rate) == sat_dir
        chi_new = chi_i[i] if frozen else chi_new
        chi_new = _clip(chi_new, low, high) if anti_windup else chi_new
        chi_out[i] = ref if is_leader[i] else chi_new
        gamma_dot_out[i] = gd_new
        gamma_ddot_out[i] = u_eff
        saturated_out[i] = sat
        violation_out[i] = abs(gd_new - 1.0) > gamma_dot_max[i] + tol or abs(u_eff) > gamma_ddot_max[i] + tol
