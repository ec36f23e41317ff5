"""The OpenAPI document and the pages that show it, served from local files.

* The bearer security scheme (``Authorization: Bearer <token>``), declared on every
  operation but the health checks, so a generated client sends the token and the
  Authorize button of ``/docs`` works. Which token an operation takes (a vehicle's
  credential, the operator's or an auditor's) is its tag: vehicle, operator, auditor.
* ``/docs`` (Swagger UI) and ``/redoc`` (ReDoc) load their scripts and styles from this
  service (the files the ``fastapi-offline`` package ships: Swagger UI, Apache-2.0;
  ReDoc, MIT), so they render on a network without Internet access.
"""

from __future__ import annotations

from importlib import resources
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.docs import (
    get_redoc_html,
    get_swagger_ui_html,
    get_swagger_ui_oauth2_redirect_html,
)
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse
from fastapi.staticfiles import StaticFiles

ASSETS_URL = "/docs/assets"
BEARER = "bearer"
PUBLIC_TAGS = {"health"}
"""Operations anyone may call: no security requirement."""


def assets_folder() -> str:
    return str(resources.files("fastapi_offline").joinpath("static"))


def openapi_document(app: FastAPI) -> dict[str, Any]:
    """The generated document with the bearer scheme on every non-public operation."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    document = get_openapi(
        title=app.title,
        version=app.version,
        description=app.description,
        routes=app.routes,
    )
    document.setdefault("components", {})["securitySchemes"] = {
        BEARER: {
            "type": "http",
            "scheme": "bearer",
            "description": "A vehicle's credential (vehicle operations), the operator's "
            "token (operator operations, and every read) or an auditor's token (reads).",
        }
    }
    for methods in document.get("paths", {}).values():
        for operation in methods.values():
            # the scheme carries the header; OpenAPI ignores a parameter named so anyway
            operation["parameters"] = [
                p
                for p in operation.get("parameters", [])
                if not (p.get("in") == "header" and p.get("name", "").lower() == "authorization")
            ]
            if not operation["parameters"]:
                del operation["parameters"]
            if not set(operation.get("tags", [])) & PUBLIC_TAGS:
                operation["security"] = [{BEARER: []}]
    app.openapi_schema = document
    return document


def add_docs(app: FastAPI) -> None:
    """``/docs``, ``/redoc`` and their assets; the document with its security scheme."""
    app.openapi = lambda: openapi_document(app)  # type: ignore[method-assign]
    app.mount(ASSETS_URL, StaticFiles(directory=assets_folder()), name="docs-assets")

    @app.get("/docs", include_in_schema=False)
    async def swagger_ui() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=str(app.openapi_url),
            title=f"{app.title} - API",
            oauth2_redirect_url="/docs/oauth2-redirect",
            swagger_js_url=f"{ASSETS_URL}/swagger-ui-bundle.js",
            swagger_css_url=f"{ASSETS_URL}/swagger-ui.css",
            swagger_favicon_url=f"{ASSETS_URL}/favicon.png",
            swagger_ui_parameters={"persistAuthorization": True},
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    async def swagger_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get("/redoc", include_in_schema=False)
    async def redoc() -> HTMLResponse:
        return get_redoc_html(
            openapi_url=str(app.openapi_url),
            title=f"{app.title} - API reference",
            redoc_js_url=f"{ASSETS_URL}/redoc.standalone.js",
            redoc_favicon_url=f"{ASSETS_URL}/favicon.png",
            with_google_fonts=False,
        )
