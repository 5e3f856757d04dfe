"""Service settings: flags, then `UBP2_*` environment variables, then defaults."""

from __future__ import annotations

import contextlib
import os
import secrets
from pathlib import Path

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class ServiceSettings(BaseSettings):
    """Everything the labeling service reads at start. Environment variables: `UBP2_<NAME>`."""

    model_config = SettingsConfigDict(env_prefix="UBP2_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=1, le=65535)
    data_dir: Path = Path("data/service")
    # Any SQLAlchemy URL; default: an SQLite file in the data directory.
    database_url: str | None = None
    # Apply Alembic migrations when the service starts (otherwise: `ubp2 db upgrade`).
    migrate_on_start: bool = True

    lease_seconds: float = Field(
        120.0, gt=0, description="how long a pair stays with one annotator"
    )
    undo_window_seconds: float = Field(
        20.0, ge=0, description="an annotator may undo a label this long after giving it"
    )
    max_leases_per_annotator: int = Field(3, ge=1, le=20)
    clip_url_ttl_seconds: float = Field(3600.0, gt=0)
    max_clip_bytes: int = Field(20 * 1024 * 1024, gt=0)
    max_body_bytes: int = Field(1024 * 1024, gt=0)
    long_poll_max_seconds: float = Field(30.0, ge=0)
    # HMAC key for signed clip URLs; default: generated once into DATA_DIR/secret.key.
    secret_key: SecretStr | None = None

    @field_validator("data_dir")
    @classmethod
    def _absolute(cls, value: Path) -> Path:
        return value.expanduser().resolve()

    @property
    def url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{self.data_dir / 'ubp2.sqlite3'}"

    @property
    def clip_dir(self) -> Path:
        return self.data_dir / "clips"

    def signing_key(self) -> bytes:
        """The HMAC key: the setting, or a random key kept in the data directory (mode 0600)."""
        if self.secret_key is not None:
            return self.secret_key.get_secret_value().encode()
        path = self.data_dir / "secret.key"
        if not path.exists():
            self.data_dir.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{secrets.token_hex(4)}.part")
            tmp.write_text(secrets.token_urlsafe(32))
            tmp.chmod(0o600)
            # link, not rename: of several workers starting at once, the first key wins.
            with contextlib.suppress(FileExistsError):
                os.link(tmp, path)
            tmp.unlink()
        return path.read_text().strip().encode()
