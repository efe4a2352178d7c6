"""Inference path of the HKFFN with its linear maps folded together: the same function, fewer ops.

Serving runs the HKFFN at batch 1, where each small op costs more in dispatch than in arithmetic.
Every map between two nonlinearities is linear, so at inference they fold (exact algebra; float
rounding differs at ~1e-6 relative):

    invariant: z K_inv = x (W_E K) + gelu(x W_1 + b_1) (W_2 K) + b_2 K        (E_inv then K_inv, Eq. 2 top)
               v_inv = y (W_D P) + gelu(y W_3 + b_3) (W_4 P) + (b_4 P + b_P)   (D_inv then Proj_inv, Eq. 3)
    variant:   Z = x W_E' + gelu(x W_1' + b_1') W_2' + b_2'                    (E_var)
               v_var from K_loc Z as above with D_var and Proj_var              (Eqs. 2 bottom, 3, 4)

where each Lift is f(x) = x W + gelu(x W_1 + b_1) W_2 + b_2 (row vectors) and P the projection.
The two matmuls on the same input (the lift's linear part and its MLP's first layer) become one.
The folded weights are cached and rebuilt whenever any parameter changes (version counters, storage pointers),
so a training step, ``load_state_dict``, an EMA update or a move to another device never leave them stale.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .dmd import localized_dmd


def _lift_parts(lift) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(W, W1, b1, W2, b2) of f(x) = x W + gelu(x W1 + b1) W2 + b2, as right-multiplied matrices."""
    return lift.lin.weight.t(), lift.mlp[0].weight.t(), lift.mlp[0].bias, lift.mlp[2].weight.t(), lift.mlp[2].bias


class _Folded:
    """Weights of one branch: encoder (optionally times K) and decoder times the projection."""

    def __init__(self, enc, dec, proj, K: torch.Tensor | None):
        W, W1, b1, W2, b2 = (t.detach() for t in _lift_parts(enc))
        if K is not None:
            K = K.detach()
            W, W2, b2 = W @ K, W2 @ K, b2 @ K
        self.k = W.shape[1]
        self.enc_in = torch.cat([W, W1], dim=1).contiguous()  # x -> [lin | hidden]
        self.enc_b = torch.cat([torch.zeros_like(b2), b1])
        self.enc_W2, self.enc_b2 = W2.contiguous(), b2
        Wd, Wd1, bd1, Wd2, bd2 = (t.detach() for t in _lift_parts(dec))
        P, bP = proj.weight.detach().t(), proj.bias.detach()
        self.a = P.shape[1]
        self.dec_in = torch.cat([Wd @ P, Wd1], dim=1).contiguous()  # y -> [v_lin | hidden]
        self.dec_b = torch.cat([torch.zeros_like(bP), bd1])
        self.dec_W2, self.dec_b2 = (Wd2 @ P).contiguous(), bd2 @ P + bP

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        u = torch.addmm(self.enc_b, x.reshape(-1, x.shape[-1]), self.enc_in)
        z = torch.addmm(u[:, :self.k] + self.enc_b2, F.gelu(u[:, self.k:]), self.enc_W2)
        return z.view(*x.shape[:-1], self.k)

    def decode(self, y: torch.Tensor) -> torch.Tensor:
        u = torch.addmm(self.dec_b, y.reshape(-1, y.shape[-1]), self.dec_in)
        v = torch.addmm(u[:, :self.a] + self.dec_b2, F.gelu(u[:, self.a:]), self.dec_W2)
        return v.view(*y.shape[:-1], self.a)


class FoldedHKFFN:
    """Cache of folded weights for one HybridKoopmanFFN (see the module docstring)."""

    def __init__(self):
        self._key: tuple | None = None
        self._params: list | None = None
        self._inv: _Folded | None = None
        self._var: _Folded | None = None

    def _version(self, hk) -> tuple:
        # hk.parameters() walks the module tree (~50 us at batch 1, a quarter of the folded HKFFN):
        # the parameter objects are listed once, their version counters read on every call. In-place
        # changes (optimiser steps, EMA updates, load_state_dict) bump the counters, a move to another
        # device or dtype (``.data`` replaced) changes the storage pointer; replacing a submodule of a
        # live HKFFN is not something the model does.
        if self._params is None:
            self._params = list(hk.parameters())
        return tuple((p._version, p.data_ptr()) for p in self._params)

    def _get(self, hk) -> tuple[_Folded, _Folded]:
        key = self._version(hk)
        if key != self._key:
            with torch.no_grad():
                self._inv = _Folded(hk.inv.E_inv, hk.inv.D_inv, hk.Proj_inv, hk.inv.K_inv)
                self._var = _Folded(hk.var.E_var, hk.var.D_var, hk.Proj_var, None)
            self._key = key
        return self._inv, self._var

    def __call__(self, hk, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inv, var = self._get(hk)
        x_inv, x_var = hk.filter(h_in)
        v_inv = inv.decode(inv.encode(x_inv))
        Z = var.encode(x_var)
        v_var = var.decode(localized_dmd(Z, hk.var.tau_w, hk.var.lam, hk.var.solver, hk.var.step))
        return v_inv, v_var
