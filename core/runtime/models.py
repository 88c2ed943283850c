"""The networks of paper Sec. 3: the speech-conditioned cVAE (face and tongue) and the face Mesh2Rig.

The frequency stack sees one 8 ms bin at a time (its convolutions run along the feature axis
only), so callers run it once per bin of a clip and gather 64-bin windows from its output
instead of recomputing each bin in every window that contains it.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

N_QUALITY = 2  # one-hot q: index 0 = gold (highest quality), 1 = silver
GOLD = 0


@dataclass(frozen=True)
class CVAEConfig:
    """Layer sizes of one cVAE; stored in the bundle manifest so loading can rebuild it."""

    out_dim: int
    # what the network hears: "mfcc_ssc" (the paper's 13 MFCC + 26 SSC every 8 ms, through the
    # frequency stack) or a speech encoder of `speech_encoder.ENCODERS` (its frames every 20 ms, projected)
    front_end: str = "mfcc_ssc"
    n_features: int = 39
    window_bins: int = 64
    context: int = 3
    freq_channels: int = 32  # 64 scored no better: held-out TTS 0.725 and 0.613 (seeds 0, 1)
    # The speech path (time stack, LSTM) is what finds a /p b m/ in the audio. At 32 and 128 it
    # under-fitted its own training lines (closure F1 0.47 on them at 3,424 steps); 128 and 256 gave
    # 0.60 there and 0.56 against 0.44 on held-out TTS, for 1.6x the training step time.
    # Wider again (192 and 384) scored lower: held-out TTS 0.675 and 0.589 (seeds 0, 1) against 0.699, 0.646.
    time_channels: int = 128
    lstm_hidden: int = 256
    fc_hidden: int = 256
    z_dim: int = 16
    n_quality: int = N_QUALITY

    def to_dict(self) -> dict:
        return asdict(self)


class FrequencyStack(nn.Module):
    """Per-bin formant analysis: 39 features -> `freq_channels`, convolving along features only."""

    def __init__(self, cfg: CVAEConfig):
        super().__init__()
        chans = (1, 16, 32, 48)
        layers: list[nn.Module] = []
        for a, b in zip(chans[:-1], chans[1:]):
            layers += [nn.Conv1d(a, b, 3, stride=2, padding=1), nn.LeakyReLU(0.2)]
        self.convs = nn.Sequential(*layers)
        length = cfg.n_features
        for _ in chans[1:]:
            length = (length + 1) // 2
        self.out = nn.Linear(chans[-1] * length, cfg.freq_channels)

    def forward(self, bins: torch.Tensor) -> torch.Tensor:
        """(..., n_features) -> (..., freq_channels)"""
        lead = bins.shape[:-1]
        x = self.convs(bins.reshape(-1, 1, bins.shape[-1]))
        return torch.relu(self.out(x.flatten(1))).reshape(*lead, -1)


class EncoderProjection(nn.Module):
    """A speech encoder's frame -> `freq_channels`: the encoder already did the frequency analysis."""

    def __init__(self, cfg: CVAEConfig):
        super().__init__()
        self.out = nn.Linear(cfg.n_features, cfg.freq_channels)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        """(..., n_features) -> (..., freq_channels)"""
        return torch.relu(self.out(frames))


def front_end(cfg: CVAEConfig) -> nn.Module:
    """The per-bin layers before the time stack, for the config's front end."""
    return FrequencyStack(cfg) if cfg.front_end == "mfcc_ssc" else EncoderProjection(cfg)


def encoder_config(out_dim: int, encoder: str, dim: int, **sizes) -> CVAEConfig:
    """A cVAE hearing a speech encoder: 16 encoder frames (320 ms) a window, projected to 128 channels."""
    return CVAEConfig(**{"window_bins": 16, "freq_channels": 128, **sizes, "out_dim": out_dim, "front_end": encoder,
                         "n_features": dim})


class TimeStack(nn.Module):
    """Collapses a 64-bin window of per-bin features to one vector (co-articulation context).

    With `cond_dim` > 0 (the decoder), the condition (z, q) is replicated along time and
    appended to the channels at the input of every layer, as in the paper (after Karras et al.).
    """

    def __init__(self, cfg: CVAEConfig, cond_dim: int):
        super().__init__()
        self.cond_dim = cond_dim
        n_layers, length = 0, cfg.window_bins
        while length > 1:
            length = (length + 1) // 2
            n_layers += 1
        c = cfg.time_channels
        self.convs = nn.ModuleList(
            nn.Conv1d((cfg.freq_channels if i == 0 else c) + cond_dim, c, 3, stride=2, padding=1)
            for i in range(n_layers)
        )

    def forward(self, windows: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """windows (B, window_bins, freq_channels), cond (B, cond_dim) -> (B, time_channels)"""
        x = windows.transpose(1, 2)
        for conv in self.convs:
            if self.cond_dim:
                x = torch.cat([x, cond[:, :, None].expand(-1, -1, x.shape[2])], 1)
            x = torch.nn.functional.leaky_relu(conv(x), 0.2)
        return x[:, :, 0]

    def folded(self, cond: torch.Tensor, length: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The layers with one constant condition (z, q) folded into per-position biases.

        Each layer convolves [x; cond replicated along time]; with one condition per clip the cond
        channels' contribution is a fixed (C_out, L_out) map (it differs at the edges, where the
        convolution pads with zeros), so the layer becomes conv(x, W_x) + bias map: fewer input channels
        and no concatenation. `forward_folded` runs them."""
        cd = self.cond_dim
        layers = []
        for conv in self.convs:
            w_c = conv.weight[:, conv.weight.shape[1] - cd:]
            bias = torch.nn.functional.conv1d(cond.reshape(1, cd, 1).expand(1, cd, length), w_c, conv.bias,
                                              stride=2, padding=1)
            layers.append((conv.weight[:, :conv.weight.shape[1] - cd].contiguous(), bias))
            length = bias.shape[2]
        return layers

    @staticmethod
    def forward_folded(layers: list[tuple[torch.Tensor, torch.Tensor]], windows: torch.Tensor) -> torch.Tensor:
        """`forward` with the layers of `folded`: (B, bins, C) -> (B, time_channels)."""
        x = windows.transpose(1, 2)
        for w, bias in layers:
            x = torch.nn.functional.leaky_relu(torch.nn.functional.conv1d(x, w, None, stride=2, padding=1) + bias,
                                               0.2)
        return x[:, :, 0]


class CVAE(nn.Module):
    """Speech-conditioned VAE over mesh offsets (paper Fig. 2)."""

    def __init__(self, cfg: CVAEConfig):
        super().__init__()
        self.cfg = cfg
        self.freq = front_end(cfg)  # shared by encoder and decoder
        self.enc_time = TimeStack(cfg, 0)
        self.dec_time = TimeStack(cfg, cfg.z_dim + cfg.n_quality)
        self.enc_lstm = nn.LSTM(cfg.time_channels, cfg.lstm_hidden, batch_first=True)
        self.dec_lstm = nn.LSTM(cfg.time_channels, cfg.lstm_hidden, batch_first=True)
        self.enc_pose = nn.Sequential(nn.Linear(cfg.out_dim, cfg.fc_hidden), nn.LeakyReLU(0.2))
        self.enc_head = nn.Sequential(
            nn.Linear(cfg.fc_hidden + cfg.lstm_hidden, cfg.fc_hidden), nn.LeakyReLU(0.2),
            nn.Linear(cfg.fc_hidden, 2 * cfg.z_dim),
        )
        self.dec_hidden = nn.Sequential(nn.Linear(cfg.lstm_hidden, cfg.fc_hidden), nn.LeakyReLU(0.2))
        self.dec_out = nn.Linear(cfg.fc_hidden, cfg.out_dim)
        init_leaky(self)

    def encode_codes(self, codes: torch.Tensor, pose: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder time-stack codes of S_{t-2..t} (B, context, time_channels) and pose a_t -> mu, logvar."""
        h = self.enc_lstm(codes)[0][:, -1]
        mu, logvar = self.enc_head(torch.cat([self.enc_pose(pose), h], 1)).chunk(2, 1)
        return mu, logvar.clamp(-12, 6)

    def decode_codes(self, codes: torch.Tensor) -> torch.Tensor:
        """codes (B, context, time_channels) for S_{t-2..t} -> mesh offsets (B, out_dim)."""
        return self.dec_out(self.dec_hidden_features(codes))

    def decode_windows(self, windows: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """Decoder hidden features (U, rows - context + 1, fc_hidden) of consecutive frames from the frequency
        codes of their windows (U, rows, bins, C), one condition per sequence (U, cond_dim): each window goes
        through the time stack once, and frame t is decoded from the codes of frames t-2..t."""
        u, rows = windows.shape[:2]
        k = self.cfg.context
        codes = self.dec_time(windows.flatten(0, 1), cond.repeat_interleave(rows, 0)).reshape(u, rows, -1)
        ctx = codes.unfold(1, k, 1).permute(0, 1, 3, 2)  # (U, rows - k + 1, k, T)
        return self.dec_hidden_features(ctx.flatten(0, 1)).reshape(u, rows - k + 1, -1)

    def dec_hidden_features(self, codes: torch.Tensor) -> torch.Tensor:
        """The decoder up to (not including) its output layer, so inference can fold that layer."""
        return self.dec_hidden(self.dec_lstm(codes)[0][:, -1])

    def decode_hidden_folded(self, bins: torch.Tensor, windows: torch.Tensor,
                             layers: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """The fast path's decoder: hidden features (rows - context + 1, fc_hidden) of consecutive frames from
        per-bin features (n_bins, n_features), the bin indices of their windows (rows, window_bins) and the
        time stack folded with the clip's condition (`TimeStack.folded`). The frequency stack runs once per
        bin, the time stack once per window, the LSTM over the codes of frames t-2..t."""
        codes = self.dec_time.forward_folded(layers, self.freq(bins)[windows])
        return self.dec_hidden_features(codes.unfold(0, self.cfg.context, 1).transpose(1, 2))

    def condition(self, z: torch.Tensor, quality: torch.Tensor) -> torch.Tensor:
        q = torch.nn.functional.one_hot(quality, self.cfg.n_quality).to(z.dtype)
        return torch.cat([z, q], 1)


def init_leaky(module: nn.Module) -> None:
    """He initialization for the leaky-ReLU stacks: PyTorch's default shrinks the signal ~1.7x per
    layer, which starves the 6-layer time stack of gradient."""
    for m in module.modules():
        if isinstance(m, (nn.Conv1d, nn.Linear)):
            nn.init.kaiming_normal_(m.weight, a=0.2, nonlinearity="leaky_relu")
            nn.init.zeros_(m.bias)


class FaceMesh2Rig(nn.Module):
    """MLP with two hidden layers from normalized mesh offsets to rig values (paper 3.2)."""

    def __init__(self, in_dim: int, n_channels: int, hidden: int = 256):
        super().__init__()
        self.in_dim, self.n_channels, self.hidden = in_dim, n_channels, hidden
        self.first = nn.Linear(in_dim, hidden)
        self.rest = nn.Sequential(
            nn.LeakyReLU(0.2), nn.Linear(hidden, hidden), nn.LeakyReLU(0.2), nn.Linear(hidden, n_channels)
        )

    def forward(self, offsets: torch.Tensor) -> torch.Tensor:
        return self.rest(self.first(offsets))

    def from_first_layer(self, h: torch.Tensor) -> torch.Tensor:
        """Rig values from the first layer's output (the fast path folds that layer into the decoder's)."""
        return self.rest(h)

    def config(self) -> dict:
        return {"in_dim": self.in_dim, "n_channels": self.n_channels, "hidden": self.hidden}
