"""Labeling service (FastAPI + SQLAlchemy). Never imports `agent`, torch or MuJoCo."""
