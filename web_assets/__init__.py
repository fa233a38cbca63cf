"""Static files the console and its reports serve (installed as ``console.web_assets``).

Not code: ``pyproject.toml`` maps this folder to the package ``console.web_assets`` so that
``importlib.resources.files("console.web_assets")`` finds it after ``pip install``.
"""
