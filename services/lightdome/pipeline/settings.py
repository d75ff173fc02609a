"""Settings of the pipeline's queue, workers and job API (environment variables in brackets)."""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field

from lightdome.common.settings import ServiceSettings


def _env(name: str, default=None):
    return os.environ.get(name, default)


class PipelineSettings(ServiceSettings):
    port: int = Field(8030, ge=0, le=65535)
    redis_url: str | None = Field(default_factory=lambda: _env("LIGHTDOME_REDIS_URL"),
                                  description="Redis for broker, results and job board (LIGHTDOME_REDIS_URL); "
                                              "none: the embedded SQLite broker")
    broker_url: str | None = Field(default_factory=lambda: _env("LIGHTDOME_BROKER_URL"),
                                   description="explicit Celery broker URL (LIGHTDOME_BROKER_URL); overrides "
                                               "redis_url for the broker only")
    data_dir: str = Field(default_factory=lambda: _env("LIGHTDOME_DATA_DIR", str(Path.home() / ".lightdome")),
                          description="where the embedded broker and job board keep their SQLite files")
    prefix: str = Field(default_factory=lambda: _env("LIGHTDOME_PREFIX", "lightdome"),
                        pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$",
                        description="queue name and Redis key prefix, so several installations (or tests) "
                                    "share one Redis without colliding (LIGHTDOME_PREFIX)")
    visibility_timeout_s: float = Field(
        float(_env("LIGHTDOME_VISIBILITY_TIMEOUT", 30)), gt=0,
        description="Redis: the task of a worker that died is redelivered this long after its last lease "
                    "renewal (LIGHTDOME_VISIBILITY_TIMEOUT; a live worker renews every timeout/6, at most 5 s)")
    task_time_limit_s: float = Field(1800, gt=0, description="hard time limit of one task")
    task_soft_time_limit_s: float = Field(1700, gt=0, description="soft time limit of one task")
    data_root: str | None = Field(default_factory=lambda: _env("LIGHTDOME_DATA_ROOT"),
                                  description="if set, the job API accepts only paths under it "
                                              "(LIGHTDOME_DATA_ROOT)")
    objects_dir: str | None = Field(default_factory=lambda: _env("LIGHTDOME_JOBS_OBJECTS_DIR"),
                                    description="if set, a job's out must lie inside it "
                                                "(LIGHTDOME_JOBS_OBJECTS_DIR)")
    captures_dir: str | None = Field(default_factory=lambda: _env("LIGHTDOME_JOBS_CAPTURES_DIR"),
                                     description="if set, a job's out may not lie inside it "
                                                 "(LIGHTDOME_JOBS_CAPTURES_DIR)")

    @property
    def queue(self) -> str:
        return f"{self.prefix}.pipeline"

    @property
    def broker(self) -> str:
        if self.broker_url:
            return self.broker_url
        if self.redis_url:
            return self.redis_url
        return f"sqla+sqlite:///{Path(self.data_dir) / 'broker.sqlite'}"

    @property
    def result_backend(self) -> str:
        if self.redis_url:
            return self.redis_url
        return f"db+sqlite:///{Path(self.data_dir) / 'results.sqlite'}"

    @property
    def board_url(self) -> str:
        """Where job records and progress events live: the Redis URL, or a SQLite file."""
        if self.redis_url:
            return self.redis_url
        return f"sqlite:///{Path(self.data_dir) / 'jobs.sqlite'}"
