"""One optimisation step of the LAT: reconstruction + VQ, A3C cycle loss (Eq. 3-4), adversarial losses (Eq. 5-6).

Batch: dict with ``frame_t`` / ``frame_tH`` float [B, 3, H, W] in [0, 1] and ``embodiment`` Long [B] (0 for all
when unknown). ``LATTrainer.train_step(batch) -> metrics`` (floats). Under DDP (``ddp=True``, process group already
initialised) the tokenizer and the discriminator are wrapped in DistributedDataParallel; dead-code restarts are
made on every rank and the codebook is then broadcast from rank 0.
"""

from __future__ import annotations

import torch
import torch.distributed as dist
import torch.nn.functional as F

from models.lat.buffer import LatentActionBuffer, sample_codes
from models.lat.model import LatentActionTokenizer
from models.lat.networks import LocalGlobalDiscriminator, discriminator_loss, generator_adversarial_loss
from models.lat.vq import perplexity, sq_distances

#: |I_{t+H} - I_t| (any channel, [0, 1] pixels) above which a pixel counts as moved (motion_weight)
MOTION_THRESHOLD = 0.03


def cycle_loss(cycle_z_e: torch.Tensor, target_codes: torch.Tensor, codebook: torch.Tensor, tau: float):
    """Eq. 4: CE over -d(\\hat z_s^e, e_k)/tau. cycle_z_e [n, l_z, C], target_codes [n, l_z] -> (loss, accuracy)."""
    logits = -sq_distances(cycle_z_e, codebook.detach()) / tau  # [n, l_z, K]
    loss = F.cross_entropy(logits.reshape(-1, logits.shape[-1]), target_codes.reshape(-1))
    acc = (logits.argmax(-1) == target_codes).float().mean()
    return loss, acc


class LATTrainer:
    def __init__(
        self, model: LatentActionTokenizer, device: str | torch.device = "cpu", ddp: bool = False, seed: int = 0
    ):
        cfg = self.cfg = model.cfg
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.disc = LocalGlobalDiscriminator(cfg).to(self.device) if cfg.use_discriminator else None
        self.ddp = ddp and dist.is_available() and dist.is_initialized()
        self.gen_fwd, self.disc_fwd = self.model, self.disc
        if self.ddp:
            from torch.nn.parallel import DistributedDataParallel as DDP

            ids = [self.device.index] if self.device.type == "cuda" else None
            self.gen_fwd = DDP(self.model, device_ids=ids)
            if self.disc is not None:
                self.disc_fwd = DDP(self.disc, device_ids=ids)
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt_g = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.9, 0.99))
        self.opt_d = (
            torch.optim.AdamW(self.disc.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, betas=(0.5, 0.9))
            if self.disc is not None
            else None
        )
        self.buffer = LatentActionBuffer(cfg.buffer_batches)
        rank = dist.get_rank() if self.ddp else 0
        self.rng = torch.Generator().manual_seed(seed * 1000 + rank)
        self.step = 0

    # ------------------------------------------------------------ stages
    def stage_cycle_inputs(self, ft: torch.Tensor, fth: torch.Tensor, emb: torch.Tensor):
        """-> (I_c [n,3,H,W], z_s codes [n,l_z]) or (None, None). I_c = this batch's I_t; z_s from the buffer."""
        cfg = self.cfg
        if not cfg.use_cycle or self.step < cfg.cycle_start_step:
            return None, None
        if cfg.use_buffer:
            if len(self.buffer) == 0:
                return None, None
            codes, _ = self.buffer.sample(emb.cpu(), cfg.cross_embodiment, self.rng)
        else:  # ablation: latent actions of the current batch only
            codes_now = self.model.encode(ft, fth).cpu()
            codes, _ = sample_codes(codes_now, emb.cpu(), emb.cpu(), cfg.cross_embodiment, self.rng)
        return ft, codes.to(self.device)

    def recon_loss(self, frame_t: torch.Tensor, recon: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Pixel MSE of I_{t+H}; with ``motion_weight`` > 0 the pixels that moved weigh 1 + motion_weight (a robot
        arm is a few % of a tabletop frame: plain MSE is then won by copying I_t and the codes carry nothing)."""
        if self.cfg.motion_weight <= 0:
            return F.mse_loss(recon, target)
        x_t = self.model.prepare(frame_t)  # [B, 3, img, img] as the decoder saw it
        moved = ((target - x_t).abs().amax(1, keepdim=True) > MOTION_THRESHOLD).float()  # [B, 1, img, img]
        w = 1.0 + self.cfg.motion_weight * moved
        return ((recon - target) ** 2 * w).mean() / w.mean()

    def train_step(self, batch: dict) -> dict:
        cfg = self.cfg
        self.model.train()
        ft = batch["frame_t"].to(self.device, non_blocking=True)
        fth = batch["frame_tH"].to(self.device, non_blocking=True)
        emb = batch.get("embodiment")
        emb = torch.zeros(ft.shape[0], dtype=torch.long) if emb is None else torch.as_tensor(emb).long()
        cyc_frames, cyc_codes = self.stage_cycle_inputs(ft, fth, emb)
        out = self.gen_fwd(ft, fth, cyc_frames, cyc_codes)

        m: dict[str, float] = {}
        recon = self.recon_loss(ft, out.recon, out.target)
        loss = cfg.recon_weight * recon + out.vq_losses["codebook"] + cfg.beta * out.vq_losses["commitment"]
        if out.cycle_z_e is not None:
            lc, acc = cycle_loss(out.cycle_z_e, cyc_codes, self.model.vq.codebook, cfg.cycle_tau)
            loss = loss + cfg.cycle_weight * lc
            m.update(cycle_ce=float(lc.detach()), cycle_acc=float(acc))
        adv = self.disc is not None and self.step >= cfg.disc_start_step
        fakes = None
        if adv:
            fakes = out.recon if out.generated is None else torch.cat([out.recon, out.generated])
            self.disc.requires_grad_(False)
            g_adv = generator_adversarial_loss(self.disc, fakes)  # plain module: no DDP sync for this pass
            self.disc.requires_grad_(True)
            loss = loss + cfg.gan_weight * g_adv
            m["g_adv"] = float(g_adv.detach())
        self.opt_g.zero_grad(set_to_none=True)
        loss.backward()
        if cfg.grad_clip > 0:
            m["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip))
        self.opt_g.step()

        if adv:
            real = torch.cat([out.target, self.model.prepare(ft)])[: fakes.shape[0]]
            d_loss = discriminator_loss(self.disc_fwd, real, fakes)
            self.opt_d.zero_grad(set_to_none=True)
            d_loss.backward()
            self.opt_d.step()
            m["d_loss"] = float(d_loss.detach())

        self.buffer.push(out.codes, emb)
        m["dead_restarts"] = float(self.stage_restart(out.z_e))
        self.step += 1
        usage = self.model.vq.usage
        m.update(
            step=self.step,
            loss=float(loss.detach()),
            recon=float(recon.detach()),
            codebook=float(out.vq_losses["codebook"].detach()),
            commitment=float(out.vq_losses["commitment"].detach()),
            perplexity=perplexity(out.codes, cfg.codebook_size),
            codes_used=float(torch.unique(out.codes).numel()),
            usage_active=float((usage > cfg.dead_code_threshold / cfg.codebook_size).sum()),
        )
        return m

    def stage_restart(self, z_e: torch.Tensor) -> int:
        cfg = self.cfg
        if self.ddp and self.step == 0:  # data-dependent codebook init differs per rank
            dist.broadcast(self.model.vq.codebook.data, src=0)
        if cfg.restart_every <= 0 or (self.step + 1) % cfg.restart_every != 0:
            return 0
        n = self.model.vq.restart_dead_codes(z_e.detach(), cfg.dead_code_threshold, self.rng)
        if self.ddp:
            dist.broadcast(self.model.vq.codebook.data, src=0)
            dist.broadcast(self.model.vq.usage, src=0)
        return n

    # ------------------------------------------------------------ resume state
    def state_tensors(self) -> tuple[dict, dict]:
        """-> (flat tensors, JSON-able meta) of model, discriminator, optimisers and step (for safetensors)."""
        from models.checkpoint import optimizer_state_to_tensors

        tensors = {f"model.{k}": v for k, v in self.model.state_dict().items()}
        meta = {"step": self.step}
        if self.disc is not None:
            tensors.update({f"disc.{k}": v for k, v in self.disc.state_dict().items()})
        for name, opt in (("opt_g", self.opt_g), ("opt_d", self.opt_d)):
            if opt is not None:
                t, j = optimizer_state_to_tensors(opt, prefix=f"{name}.")
                tensors.update(t)
                meta[name] = j
        return tensors, meta

    def load_state_tensors(self, tensors: dict, meta: dict) -> None:
        from models.checkpoint import load_into, optimizer_state_from_tensors

        load_into(self.model, {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}, "resume model")
        if self.disc is not None:
            load_into(self.disc, {k[5:]: v for k, v in tensors.items() if k.startswith("disc.")}, "resume disc")
        for name, opt in (("opt_g", self.opt_g), ("opt_d", self.opt_d)):
            if opt is not None and name in meta:
                optimizer_state_from_tensors(opt, tensors, meta[name], prefix=f"{name}.")
        self.step = int(meta.get("step", 0))
