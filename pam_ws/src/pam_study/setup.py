from setuptools import find_packages, setup

package_name = "pam_study"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", ["config/robustness.yaml", "config/gain_sweep_c_lambda.yaml", "config/gain_sweep_valves.yaml",
                                               "config/section6.yaml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="pam_ws maintainers",
    maintainer_email="maintainers@pam-ws.invalid",
    description="Studies over seeds and parameters on the batch/kernel path: resumable chunks, local processes "
                "or a Dask cluster, tidy table and HTML report.",
    license="Apache-2.0",
    entry_points={"console_scripts": [
        "pam_study = pam_study.cli:main",
        "pam_study_bench = pam_study.bench:main",
    ]},
)
