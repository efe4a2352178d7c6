"""Inference path of the HKFFN with its linear maps folded together: the same function, fewer ops.

Serving runs the HKFFN at batch 1, where each small op costs more in dispatch than in arithmetic.
Every map between two nonlinearities is linear, so at inference they fold (exact algebra; float
rounding differs at ~1e-6 relative):

    invariant: z K_inv = x (W_E K) + gelu(x W_1 + b_1) (W_2 K) + b_2 K        (E_inv then K_inv, Eq. 2 top)
               v_inv = y (W_D P) + gelu(y W_3 + b_3) (W_4 P) + (b_4 P + b_P)   (D_inv then Proj_inv, Eq. 3)
    variant:   Z = x W_E' + gelu(x W_1' + b_1') W_2' + b_2'                    (E_var)
               v_var from K_loc Z as above with D_var and Proj_var              (Eqs. 2 bottom, 3, 4)

where each Lift is f(x) = x W + gelu(x W_1 + b_1) W_2 + b_2 (row vectors) and P the projection.
The two matmuls on the same input (the lift's linear part and its MLP's first layer) become one, and
its bias carries the second layer's (b_2 K, b_4 P + b_P). When both branches have the same shapes
(koopman_dim == dynamic_dim, as in every preset) their weights are stacked and the two branches run
as one batched matmul per layer: X_inv and X_var go through the encoders together, and [z K_inv, K_loc Z]
through the decoders together, halving the ops.
The folded weights are cached and rebuilt whenever any parameter changes (version counters, storage
pointers), so a training step, ``load_state_dict``, an EMA update or a move to another device never
leave them stale.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from .dmd import localized_dmd


def _lift_parts(lift) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """(W, W1, b1, W2, b2) of f(x) = x W + gelu(x W1 + b1) W2 + b2, as right-multiplied matrices."""
    return lift.lin.weight.t(), lift.mlp[0].weight.t(), lift.mlp[0].bias, lift.mlp[2].weight.t(), lift.mlp[2].bias


def _fold_layer(W, W1, b1, W2, b2, post=None, post_b=None):
    """One lift, optionally followed by a linear map ``post`` (+ ``post_b``), as (W_in, b_in, W_out):
    f(x) post + post_b = u[:, :o] + gelu(u[:, o:]) W_out with u = x W_in + b_in."""
    if post is not None:
        W, W2, b2 = W @ post, W2 @ post, b2 @ post
        if post_b is not None:
            b2 = b2 + post_b
    return torch.cat([W, W1], dim=1).contiguous(), torch.cat([b2, b1]), W2.contiguous()


class _Folded:
    """Weights of one branch: encoder (optionally times K) and decoder times the projection."""

    def __init__(self, enc, dec, proj, K: torch.Tensor | None):
        e = [t.detach() for t in _lift_parts(enc)]
        self.k = e[0].shape[1]
        self.enc_in, self.enc_b, self.enc_W2 = _fold_layer(*e, post=None if K is None else K.detach())
        d = [t.detach() for t in _lift_parts(dec)]
        P, bP = proj.weight.detach().t(), proj.bias.detach()
        self.a = P.shape[1]
        self.dec_in, self.dec_b, self.dec_W2 = _fold_layer(*d, post=P, post_b=bP)

    @staticmethod
    def _layer(x, W_in, b_in, W_out, o):
        u = torch.addmm(b_in, x.reshape(-1, x.shape[-1]), W_in)
        return torch.addmm(u[:, :o], F.gelu(u[:, o:]), W_out).view(*x.shape[:-1], o)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self._layer(x, self.enc_in, self.enc_b, self.enc_W2, self.k)

    def decode(self, y: torch.Tensor) -> torch.Tensor:
        return self._layer(y, self.dec_in, self.dec_b, self.dec_W2, self.a)


class _Stacked:
    """Both branches' folded weights stacked on a leading axis of 2 (0 = invariant, 1 = variant)."""

    def __init__(self, inv: _Folded, var: _Folded):
        self.k, self.a = inv.k, inv.a
        st = lambda n: torch.stack([getattr(inv, n), getattr(var, n)])  # noqa: E731
        self.enc_in, self.enc_W2, self.dec_in, self.dec_W2 = st("enc_in"), st("enc_W2"), st("dec_in"), st("dec_W2")
        self.enc_b, self.dec_b = st("enc_b").unsqueeze(1), st("dec_b").unsqueeze(1)

    @staticmethod
    def _layer(x, W_in, b_in, W_out, o):  # x (2, N, i)
        u = torch.baddbmm(b_in, x, W_in)
        return torch.baddbmm(u[..., :o], F.gelu(u[..., o:]), W_out)


class FoldedHKFFN:
    """Cache of folded weights for one HybridKoopmanFFN (see the module docstring)."""

    def __init__(self):
        self._key: tuple | None = None
        self._params: list | None = None
        self._inv: _Folded | None = None
        self._var: _Folded | None = None
        self._stacked: _Stacked | None = None

    def _version(self, hk) -> tuple | None:
        # hk.parameters() walks the module tree (~50 us at batch 1, a quarter of the folded HKFFN):
        # the parameter objects are listed once, their version counters read on every call. In-place
        # changes (optimiser steps, EMA updates, load_state_dict) bump the counters, a move to another
        # device or dtype (``.data`` replaced) changes the storage pointer; replacing a submodule of a
        # live HKFFN is not something the model does. A model built under inference_mode has no
        # version counters: None, and the weights are folded afresh on every call.
        if self._params is None:
            self._params = list(hk.parameters())
        if any(p.is_inference() for p in self._params):
            return None
        return tuple((p._version, p.data_ptr()) for p in self._params)

    def _get(self, hk) -> tuple[_Folded, _Folded, _Stacked | None]:
        key = self._version(hk)
        if key is None or key != self._key:
            with torch.no_grad():
                self._inv = _Folded(hk.inv.E_inv, hk.inv.D_inv, hk.Proj_inv, hk.inv.K_inv)
                self._var = _Folded(hk.var.E_var, hk.var.D_var, hk.Proj_var, None)
                same = all(getattr(self._inv, n).shape == getattr(self._var, n).shape
                           for n in ("enc_in", "enc_W2", "dec_in", "dec_W2"))
                self._stacked = _Stacked(self._inv, self._var) if same else None
            self._key = key
        return self._inv, self._var, self._stacked

    def __call__(self, hk, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inv, var, st = self._get(hk)
        dmd = lambda Z: localized_dmd(Z, hk.var.tau_w, hk.var.lam, hk.var.solver, hk.var.step)  # noqa: E731
        if st is None:  # branches of different widths: one after the other
            x_inv, x_var = hk.filter(h_in)
            return inv.decode(inv.encode(x_inv)), var.decode(dmd(var.encode(x_var)))
        B, T, D = h_in.shape
        # [X_inv; X_var] = [P; I - P] h_in in one matmul along tau (Eq. 1), then (2, B*T, D) for the stacked maps
        xs = (hk.filter.stacked_projector(h_in.dtype, h_in.device) @ h_in).view(B, 2, T, D)
        z = st._layer(xs.transpose(0, 1).reshape(2, B * T, D), st.enc_in, st.enc_b, st.enc_W2, st.k)
        z_var = dmd(z[1].view(B, T, st.k)).view(1, B * T, st.k)
        v = st._layer(torch.cat([z[:1], z_var]), st.dec_in, st.dec_b, st.dec_W2, st.a)
        return v[0].view(B, T, st.a), v[1].view(B, T, st.a)
