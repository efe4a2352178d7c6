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
The fold is explicit: ``HybridKoopmanFFN.fold_for_inference()`` (called through
``KoopmanFlowNet.fold_for_inference()`` by the runtime, once, after the weights are loaded) builds a
:class:`FoldedHKFFN` from the weights as they are then. It is a snapshot: ``train()``,
``load_state_dict`` and ``unfold()`` drop it, and nothing else changes the weights of a served model.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F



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
    """The folded weights of one HybridKoopmanFFN, taken once (see the module docstring)."""

    def __init__(self, hk):
        with torch.no_grad():
            self.inv = _Folded(hk.inv.E_inv, hk.inv.D_inv, hk.Proj_inv, hk.inv.K_inv)
            self.var = _Folded(hk.var.E_var, hk.var.D_var, hk.Proj_var, None)
            same = all(getattr(self.inv, n).shape == getattr(self.var, n).shape
                       for n in ("enc_in", "enc_W2", "dec_in", "dec_W2"))
            self.stacked = _Stacked(self.inv, self.var) if same else None
            P = hk.filter.projector()
            self.P = P.detach().clone()  # X_inv = P h along tau (Eq. 1)
            self.PS = torch.cat([P, torch.eye(P.shape[0], dtype=P.dtype, device=P.device) - P]).detach()  # [P; I - P]
        self.dmd = hk.var.dmd  # the branch's own settings (step, rank, radius clamp), the plain solves

    def __call__(self, h_in: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        inv, var, st, dmd = self.inv, self.var, self.stacked, self.dmd
        if st is None:  # branches of different widths: one after the other
            x_inv = self.P.to(h_in.dtype) @ h_in
            return inv.decode(inv.encode(x_inv)), var.decode(dmd(var.encode(h_in - x_inv)))
        B, T, D = h_in.shape
        # [X_inv; X_var] = [P; I - P] h_in in one matmul along tau (Eq. 1), then (2, B*T, D) for the stacked maps
        xs = (self.PS.to(h_in.dtype) @ h_in).view(B, 2, T, D)
        z = st._layer(xs.transpose(0, 1).reshape(2, B * T, D), st.enc_in, st.enc_b, st.enc_W2, st.k)
        z_var = dmd(z[1].view(B, T, st.k)).view(1, B * T, st.k)
        v = st._layer(torch.cat([z[:1], z_var]), st.dec_in, st.dec_b, st.dec_W2, st.a)
        return v[0].view(B, T, st.a), v[1].view(B, T, st.a)
