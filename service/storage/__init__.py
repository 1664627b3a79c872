"""Persistent storage of the enrolment service (adapters: files and the database)."""
