from setuptools import find_packages, setup

package_name = "pam_offline"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/arm4.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="Offline runner (no ROS): N trials of plant + reference + controller on the nodes' core code; Section III example; benchmarks.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "pam_offline = pam_offline.cli:main",
        "pam_section3 = pam_offline.section3:main",
        "pam_bench = pam_offline.bench:main",
        "pam_bench_law = pam_offline.bench_law:main",
    ]},
)
