from setuptools import find_packages, setup

package_name = "pam_live"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/layouts", ["share/pam_live_layout.json"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="pam_live: the contract topics of a running stack on the Foxglove WebSocket protocol, and a layout.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "pam_live = pam_live.bridge:main",
    ]},
)
