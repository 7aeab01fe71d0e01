"""Albumentations suites for leaf images: a standard suite for every training image, a strong one for ``augment``.

The strong suite follows the reference thesis: mostly defocus, fog, noise, brightness/contrast and stronger
HSV shifts; less often colour jitter, RGB shift, channel shuffle, channel dropout, inversion and sepia. Every
probability sits in `AugmentConfig` (``data.augment`` in the mildew configs).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

__all__ = ["AugmentConfig", "standard_suite", "strong_suite"]


@dataclass(frozen=True)
class AugmentConfig:
    """Probabilities (p_*) and strengths of each transform."""

    p_hflip: float = 0.5
    p_vflip: float = 0.5
    p_affine: float = 0.5
    shift: float = 0.05  # fraction of the image size
    rotate_deg: float = 20.0
    p_hsv: float = 0.3
    # strong suite: frequent
    p_defocus: float = 0.4
    p_fog: float = 0.3
    p_noise: float = 0.4
    p_brightness_contrast: float = 0.5
    p_strong_hsv: float = 0.5
    # strong suite: rare
    p_color_jitter: float = 0.1
    p_rgb_shift: float = 0.1
    p_channel_shuffle: float = 0.05
    p_channel_dropout: float = 0.05
    p_invert: float = 0.02
    p_sepia: float = 0.05

    def __post_init__(self):
        for field in fields(self):
            value = getattr(self, field.name)
            if field.name.startswith("p_") and not 0 <= value <= 1:
                raise ValueError(f"augment.{field.name} is a probability in [0, 1], got {value!r}")
        if not 0 <= self.shift < 0.5:
            raise ValueError(f"augment.shift is a fraction of the image size in [0, 0.5), got {self.shift!r}")
        if not 0 <= self.rotate_deg <= 180:
            raise ValueError(f"augment.rotate_deg must be in [0, 180] degrees, got {self.rotate_deg!r}")


def standard_suite(config: AugmentConfig = AugmentConfig()):
    """Flips, a small shift + rotation (either way, borders filled black), a mild HSV shift."""
    import albumentations as A

    return A.Compose(
        [
            A.HorizontalFlip(p=config.p_hflip),
            A.VerticalFlip(p=config.p_vflip),
            A.Affine(
                translate_percent=(-config.shift, config.shift),
                rotate=(-config.rotate_deg, config.rotate_deg),
                border_mode=0,
                p=config.p_affine,
            ),
            A.HueSaturationValue(hue_shift_limit=5, sat_shift_limit=15, val_shift_limit=10, p=config.p_hsv),
        ]
    )


def strong_suite(config: AugmentConfig = AugmentConfig()):
    """The ``augment`` variant's photometric suite (geometry comes from the standard suite)."""
    import albumentations as A

    return A.Compose(
        [
            A.Defocus(radius=(1, 3), alias_blur=(0.1, 0.3), p=config.p_defocus),
            A.RandomFog(fog_coef_range=(0.1, 0.3), alpha_coef=0.08, p=config.p_fog),
            A.GaussNoise(std_range=(0.02, 0.08), p=config.p_noise),
            A.RandomBrightnessContrast(brightness_limit=0.25, contrast_limit=0.25, p=config.p_brightness_contrast),
            A.HueSaturationValue(hue_shift_limit=12, sat_shift_limit=30, val_shift_limit=25, p=config.p_strong_hsv),
            A.ColorJitter(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.05, p=config.p_color_jitter),
            A.RGBShift(r_shift_limit=15, g_shift_limit=15, b_shift_limit=15, p=config.p_rgb_shift),
            A.ChannelShuffle(p=config.p_channel_shuffle),
            A.ChannelDropout(channel_drop_range=(1, 1), fill=0, p=config.p_channel_dropout),
            A.InvertImg(p=config.p_invert),
            A.ToSepia(p=config.p_sepia),
        ]
    )
